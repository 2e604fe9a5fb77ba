"""The scheduled refresh: its configuration and the records its stages report."""
