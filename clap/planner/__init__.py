"""Planner backbones: the Backbone protocol CLAP trains prompts against, and the reference planner."""
