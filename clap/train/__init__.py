"""CLAP prompt training: contrastive direction discovery (stage 1), then regularised prompt optimisation (stage 2)."""
