"""Hand an augmented set on: a NAVSIM-layout folder whose kept edits stand in for the original images.

The log pickles are copied byte for byte, so every field (poses, trajectories, annotations, calibration, the names
of the camera files) is unchanged and NAVSIM's tools and ``clap ingest`` read the folder as they read the source.
Only the camera files of frames with a kept edit differ; every other sensor file (the cameras that were not edited,
lidar, frames without an edit) is a hard link to the original where the filesystem allows, else a copy. A manifest
lists every frame of the exported logs: edited, rejected (the original images kept), or not edited.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow.dataset as pads

from clap.augment.settings import EDITED_CAMERAS
from clap.augment.store import current_rows
from clap.catalog import Catalog
from clap.errors import ClapError
from clap.navsim.reader import load_log_pickle
from clap.navsim.writer import atomic_write_bytes
from clap.planner.data import AUGMENTED_ROOT
from clap.progress import progress

MANIFEST = "augmentation_manifest.json"
CAMERA_KEYS = {c: c.upper() for c in EDITED_CAMERAS}  # cam_f0 -> the pickle's CAM_F0


@dataclass(frozen=True, slots=True)
class ExportSummary:
    out: Path
    logs: int
    frames: int
    edited: int
    rejected: int
    not_edited: int


def _place(src: Path, dst: Path) -> None:
    """``dst`` holds ``src``'s bytes: a hard link where possible (no second copy of a whole data set), else a copy,
    written under a temporary name first so an interrupted export leaves no half file."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    try:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            tmp.unlink()


def export_augmented(catalog: Catalog, condition: str, split: str, out: str | Path, editor: str = "classical",
                     show_progress: bool | None = None) -> ExportSummary:
    out = Path(out).resolve()
    if (out / "navsim_logs").exists() and any((out / "navsim_logs").iterdir()):
        raise ClapError(f"{out} already holds NAVSIM logs; export into an empty folder")
    rows = current_rows(catalog, editor)
    rows = rows[(rows.split == split) & (rows.condition == condition)]
    if rows.empty:
        raise ClapError(f"no {editor} {condition} edits of split {split!r} in the catalog at {catalog.root}; run "
                        f"`clap augment --conditions {condition} --splits {split}` first")
    frames = catalog.read_table("frames", filter=pads.field("split") == split,
                                columns=["token", "log_name", "source", "sensor_root"]).to_pandas()
    logs = frames[frames.log_name.isin(set(rows.log_name))].drop_duplicates("log_name")
    by_token = rows.set_index("token")
    base = Path(catalog.root) / AUGMENTED_ROOT
    manifest, counts = [], {"edited": 0, "rejected": 0, "not_edited": 0}
    n_frames = 0
    with progress(f"export {condition} {split}", len(logs), show_progress) as advance:
        for log in logs.itertuples(index=False):
            sensor_root = Path(log.sensor_root)
            navsim_root = sensor_root.parent.parent  # <root>/sensor_blobs/<split>
            pickle_path = navsim_root / log.source
            if not pickle_path.is_file():
                raise ClapError(f"log {log.log_name}: its pickle {pickle_path} is gone; the source data set moved")
            target_sensors = out / "sensor_blobs" / split
            for frame in load_log_pickle(pickle_path):
                n_frames += 1
                token = frame["token"]
                edit = by_token.loc[token] if token in by_token.index else None
                kept = edit is not None and edit.status == "kept"
                for cam, info in frame["cams"].items():
                    rel = info["data_path"]
                    key = cam.lower()
                    src = base / edit[key] if kept and key in CAMERA_KEYS else sensor_root / rel
                    if src.exists():
                        _place(src, target_sensors / rel)
                lidar = frame.get("lidar_path")
                if lidar and (sensor_root / lidar).exists():
                    _place(sensor_root / lidar, target_sensors / lidar)
                status = "edited" if kept else "rejected" if edit is not None else "not_edited"
                counts[status] += 1
                entry = {"token": token, "log_name": log.log_name, "status": status}
                if edit is not None:
                    entry.update(preset=json.loads(edit.preset_json), attempt=int(edit.attempt),
                                 corner_shift_px=_num(edit.corner_shift_px),
                                 min_tile_edge_recall=_num(edit.min_tile_edge_recall), gate_reason=edit.gate_reason)
                manifest.append(entry)
            _place(pickle_path, out / "navsim_logs" / split / pickle_path.name)
            advance()
    editors = rows[["editor", "model", "editor_fingerprint", "prompt_hash", "edit_root"]].drop_duplicates()
    doc = {"condition": condition, "split": split, "catalog": str(catalog.root),
           "augmented_frames_version": catalog.version("augmented_frames"),
           "editor": json.loads(editors.to_json(orient="records")), "counts": counts, "frames": manifest}
    atomic_write_bytes(out / MANIFEST, json.dumps(doc, indent=1).encode())
    return ExportSummary(out, len(logs), n_frames, counts["edited"], counts["rejected"], counts["not_edited"])


def _num(x) -> float | None:
    return None if x is None or pd.isna(x) else float(x)
