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
from clap.paths import under_root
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


def _log_plan(log, split: str, out: Path, base: Path, by_token: pd.DataFrame
              ) -> tuple[Path, list[tuple[Path, Path]], list[dict]]:
    """One log's pickle, the (source, target) of every sensor file it exports, and its frames' manifest entries.

    Every path that comes from data (the frames row's pickle, the pickle's camera and lidar paths, the edit row's
    file) is checked to stay under its root before anything is written: a row or a log that names
    ``../../elsewhere`` or an absolute path is refused, never followed."""
    sensor_root = Path(log.sensor_root)
    navsim_root = sensor_root.parent.parent  # <root>/sensor_blobs/<split>
    pickle_path = under_root(navsim_root, log.source, f"log {log.log_name} (frames row), its pickle")
    if not pickle_path.is_file():
        raise ClapError(f"log {log.log_name}: its pickle {pickle_path} is gone; the source data set moved")
    target_sensors = under_root(out / "sensor_blobs", split, "--split")
    files, entries = [], []
    for frame in load_log_pickle(pickle_path):
        token = frame["token"]
        where = f"log {log.log_name} ({pickle_path}), frame {token}"
        edit = by_token.loc[token] if token in by_token.index else None
        kept = edit is not None and edit.status == "kept"
        for cam, info in frame["cams"].items():
            key = cam.lower()
            target = under_root(target_sensors, info["data_path"], f"{where}, {cam} data_path")
            if kept and key in CAMERA_KEYS:
                src = under_root(base, edit[key], f"augmented_frames row of frame {token}, {key}")
            else:
                src = under_root(sensor_root, info["data_path"], f"{where}, {cam} data_path")
            if src.exists():
                files.append((src, target))
        lidar = frame.get("lidar_path")
        if lidar:
            src = under_root(sensor_root, lidar, f"{where}, lidar_path")
            if src.exists():
                files.append((src, under_root(target_sensors, lidar, f"{where}, lidar_path")))
        status = "edited" if kept else "rejected" if edit is not None else "not_edited"
        entry = {"token": token, "log_name": log.log_name, "status": status}
        if edit is not None:
            entry.update(preset=json.loads(edit.preset_json), attempt=int(edit.attempt),
                         corner_shift_px=_num(edit.corner_shift_px),
                         min_tile_edge_recall=_num(edit.min_tile_edge_recall), gate_reason=edit.gate_reason)
        entries.append(entry)
    files.append((pickle_path, under_root(out / "navsim_logs", f"{split}/{pickle_path.name}", "--split")))
    return pickle_path, files, entries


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
    logs = list(frames[frames.log_name.isin(set(rows.log_name))].drop_duplicates("log_name").itertuples(index=False))
    by_token = rows.set_index("token")
    base = Path(catalog.root) / AUGMENTED_ROOT
    for log in logs:  # every path checked before the first file is placed: a refused export writes nothing
        _log_plan(log, split, out, base, by_token)
    manifest, counts = [], {"edited": 0, "rejected": 0, "not_edited": 0}
    with progress(f"export {condition} {split}", len(logs), show_progress) as advance:
        for log in logs:
            _, files, entries = _log_plan(log, split, out, base, by_token)
            for src, target in files:  # the pickle last: a log is listed once its sensor files are in place
                _place(src, target)
            for entry in entries:
                counts[entry["status"]] += 1
            manifest += entries
            advance()
    editors = rows[["editor", "model", "editor_fingerprint", "instructions_hash", "edit_root"]].drop_duplicates()
    doc = {"condition": condition, "split": split, "catalog": str(catalog.root),
           "augmented_frames_version": catalog.version("augmented_frames"),
           "editor": json.loads(editors.to_json(orient="records")), "counts": counts, "frames": manifest}
    atomic_write_bytes(out / MANIFEST, json.dumps(doc, indent=1).encode())
    return ExportSummary(out, len(logs), len(manifest), counts["edited"], counts["rejected"], counts["not_edited"])


def _num(x) -> float | None:
    return None if x is None or pd.isna(x) else float(x)
