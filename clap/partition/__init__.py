"""Which frames are challenging: the partition a prompt run trains from (here from the world's oracle), the
validation split carved from its trainval pool, and the labelled frames a run sees."""
