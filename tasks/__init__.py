"""Thin Prefect tasks: orchestration policy on the decorator, one call into ``clap``."""
