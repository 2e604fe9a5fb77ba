"""The unit the flows cache and retry: train a method's prompts for one scope and seed, then evaluate them on
held-out frames; and the run's commit of both tables. It sits above both clap.train and clap.evaluate."""
