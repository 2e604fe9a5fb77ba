"""The declared datasets of the clap catalog (``catalog.yaml``), shipped as package data."""

from importlib import resources


def spec_path():
    """Path of the ``catalog.yaml`` that ships with this package."""
    return resources.files(__name__) / "catalog.yaml"
