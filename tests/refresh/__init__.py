"""Tests of refresh."""
