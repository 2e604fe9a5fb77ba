"""Rain and dusk augmentation: condition presets, image editors (classical, Qwen-Image-Edit), the geometry
gate, and the augmented_frames table with its NAVSIM-layout sensor mirror."""
