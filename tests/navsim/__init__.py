"""Tests of navsim."""
