"""The ``clap`` command line: the outermost layer, over the flows and the library.

One module per command group (``clap_cli/world.py`` is ``clap world ...``), each command an importable function;
``main.py`` puts them together. Flows are imported inside the commands that run them, so ``clap catalog ...`` and
``--help`` start without loading Prefect.
"""
