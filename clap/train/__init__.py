"""CLAP prompt training: contrastive direction discovery (stage 1), then regularised prompt optimisation (stage 2),
batched over configurations on one roadblock's cached frames; the paper's recipe, its ablations and the soft prompt."""
