"""Which prompt pair each roadblock's vehicles use: a candidate replaces the current pair only when it measurably
beats it on held-out frames, and every decision is recorded with its numbers (the ``prompt_registry`` table)."""
