"""Planner backbones: the Backbone protocol CLAP trains prompts against and its declared capabilities, the reference
planner, the Qwen2.5-VL / Qwen3-VL adapter and its planner, and the factory that rebuilds any kind from the catalog."""
