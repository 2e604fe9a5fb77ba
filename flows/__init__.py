"""Prefect flows: each composes the tasks of one pipeline stage."""
