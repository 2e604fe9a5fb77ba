"""Tests of harnesses."""
