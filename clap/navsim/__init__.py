"""NAVSIM / OpenScene log reading: poses, windows, routes, roadblocks, ingestion.

The on-disk format is documented in docs/ingestion.md; the reader parses
metadata only and never decodes an image.
"""

CAMERAS: tuple[str, ...] = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
