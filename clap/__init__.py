"""clap: per-roadblock contrastive soft prompts for frozen driving planners.

The library layer. It holds typed records and plain functions and never imports
prefect; orchestration lives in ``tasks/`` and ``flows/``.
"""

__version__ = "0.1.0"
