"""Benchmarks: each writes the figures docs/benchmarks.md cites, with the machine and the date, and each has a
``--quick`` mode that tests/harnesses/test_benchmarks.py runs so none can rot. Run them from the repository root as modules,
e.g. ``python -m benchmarks.prefix_cache``."""
