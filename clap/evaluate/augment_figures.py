"""The augmentation section of the report: the four cameras before and after each condition's edit for a few frames
per roadblock (the paper's figure), and the edits the geometry gate rejected, with their scores."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from clap.augment.settings import EDITED_CAMERAS
from clap.augment.store import current_rows
from clap.catalog import Catalog
from clap.planner.data import AUGMENTED_ROOT

CELL = (256, 144)  # each camera drawn at this size (the world's 128x72 renders upscaled, nearest neighbour)
_GAP = 4


def _cell(path: Path, label: str | None = None) -> np.ndarray:
    img = cv2.imread(str(path))
    if img is None:
        img = np.full((CELL[1], CELL[0], 3), 40, np.uint8)
    img = cv2.resize(img, CELL, interpolation=cv2.INTER_NEAREST if img.shape[1] < CELL[0] else cv2.INTER_AREA)
    if label:
        cv2.putText(img, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _row(cells: list[np.ndarray]) -> np.ndarray:
    gap = np.full((CELL[1], _GAP, 3), 255, np.uint8)
    out = [cells[0]]
    for c in cells[1:]:
        out += [gap, c]
    return np.hstack(out)


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    gap = np.full((_GAP * 3, rows[0].shape[1], 3), 255, np.uint8)
    out = [rows[0]]
    for r in rows[1:]:
        out += [gap, r]
    return np.vstack(out)


def _frames(catalog: Catalog, rows: pd.DataFrame) -> pd.DataFrame:
    frames = catalog.read_table("frames", columns=["token", "sensor_root"]).to_pandas()
    return rows.merge(frames, on="token", how="left")


def edit_grid(catalog: Catalog, out: Path, per_roadblock: int = 1, split: str = "test",
              editor: str = "classical") -> Path | None:
    """Per roadblock, ``per_roadblock`` frames: the recorded cameras, then each condition's kept edit of them."""
    rows = current_rows(catalog, editor)
    rows = rows[(rows.split == split) & (rows.status == "kept")]
    if rows.empty:
        return None
    rows = _frames(catalog, rows)
    base = Path(catalog.root) / AUGMENTED_ROOT
    conditions = sorted(rows.condition.unique(), key=["rain", "dusk"].index)
    picked = []
    for rb, g in rows.groupby("roadblock_id", sort=True):
        both = g.groupby("token").condition.nunique()
        tokens = sorted(both[both == len(conditions)].index)
        # frames spread over the roadblock's drive, not its first few
        picked += [(rb, t) for t in tokens[:: max(1, len(tokens) // per_roadblock)][:per_roadblock]]
    blocks = []
    for rb, token in picked:
        g = rows[rows.token == token].set_index("condition")
        first = g.iloc[0]
        blocks.append(_row([_cell(Path(first.sensor_root) / first[f"source_{c}"],
                                  f"{rb} {c.upper()}" if c == "cam_f0" else c.upper()) for c in EDITED_CAMERAS]))
        for cond in conditions:
            blocks.append(_row([_cell(base / g.loc[cond, c], cond if c == "cam_f0" else None)
                                for c in EDITED_CAMERAS]))
    path = out / "augmentation.jpg"
    cv2.imwrite(str(path), _stack(blocks), [cv2.IMWRITE_JPEG_QUALITY, 88])
    return path


def rejected_edits(catalog: Catalog, out: Path, limit: int = 6, editor: str = "classical"
                   ) -> tuple[pd.DataFrame, Path | None]:
    """Every rejected edit (its scores and reason), and a figure of the first ``limit``: recorded front camera
    beside the last attempt the gate refused."""
    rows = current_rows(catalog, editor)
    rej = rows[rows.status == "rejected"].sort_values(["split", "roadblock_id", "timestamp_us"])
    table = rej[["token", "split", "roadblock_id", "condition", "attempt", "corner_shift_px", "min_tile_edge_recall",
                 "gate_reason"]].reset_index(drop=True)
    if rej.empty:
        return table, None
    rej = _frames(catalog, rej.head(limit))
    base = Path(catalog.root) / AUGMENTED_ROOT
    blocks = [_row([_cell(Path(r.sensor_root) / r.source_cam_f0, f"{r.token[:8]} recorded"),
                    _cell(base / r.cam_f0, f"{r.condition}: shift {r.corner_shift_px:.1f}px, "
                                           f"recall {r.min_tile_edge_recall:.2f}")])
              for r in rej.itertuples()]
    path = out / "rejected_edits.jpg"
    cv2.imwrite(str(path), _stack(blocks), [cv2.IMWRITE_JPEG_QUALITY, 88])
    return table, path
