"""Route-segment labeling: which stretches of a route hold a non-trivial driving decision, with what labels.

A labeler sees one route at a time (frames, telemetry, map context) and knows nothing of planners or training;
clap.partition turns its segments into a partition.
"""
