"""Tests of partition."""
