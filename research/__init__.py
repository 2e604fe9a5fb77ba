"""The method research: how the shipped methods were chosen (research/journal.md, rounds 1-23), runnable as modules from
the repository root, e.g. ``python -m research.validation_methods --workdir demo_data --variants clap``.

Not part of the product: nothing under clap/, tasks/ or flows/ imports it. ``research.engine`` holds the knobs the
rounds tried on top of the product's training code; the other modules are the rounds' scripts. Every script reads
the validation split only (never the test split), except where its docstring says otherwise.
"""
