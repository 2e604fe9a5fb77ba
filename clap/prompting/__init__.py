"""What applying a roadblock's prompts needs, at evaluation and at deployment: the prompt set and its file, the
per-frame gate, the frame-conditioned mixture, and the frame features they read. Training writes these records;
evaluation reads them; neither needs the other."""
