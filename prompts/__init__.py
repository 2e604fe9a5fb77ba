"""Versioned prompt text (labeling, edit instructions, notice hints), shipped as package data."""
