"""A seeded synthetic driving world that writes genuine NAVSIM-format logs and camera images.

No NAVSIM data can be downloaded here, yet every stage must run for real: this
world is the embedded default. Its roads hold long-tail scenario roadblocks with
fixed static layouts (construction, stop sign, blocked lane, crosswalk, sharp
curve, slow bus) among ordinary ones; each traversal varies the dynamics.
"""
