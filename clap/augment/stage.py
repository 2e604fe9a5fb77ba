"""Edit one roadblock's frames of one split into each condition: presets, the editor, the gate, atomic writes.

An edit is identified by its key (the source pixels, the condition, the run's seed and retries, the editor's
fingerprint and the gate's settings): a key already in the table, with its files on disk, is never edited again. A
failed gate is retried with a fresh preset, then recorded as rejected with the last attempt's scores; a rejected edit
is kept out of the NAVSIM mirror (under ``rejected/``), so no reader can take it for a kept one.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from clap.augment.editor import ImageEditor
from clap.augment.geometry_gate import GateScores, check_against, reference
from clap.augment.presets import draw_preset
from clap.augment.settings import EDITED_CAMERAS, AugmentSettings
from clap.augment.sources import FRAME_FIELDS, LABEL_FIELDS, SAMPLE_FIELDS
from clap.errors import ClapError
from clap.hashing import bytes_digest, stable_hash
from clap.navsim.writer import atomic_write_bytes
from clap.paths import under_root
from clap.planner.data import AUGMENTED_ROOT, suffixed

INHERITED = tuple(dict.fromkeys(f for f in (*FRAME_FIELDS, *SAMPLE_FIELDS, *LABEL_FIELDS)
                                if f not in ("sensor_root", *EDITED_CAMERAS)))


@dataclass(frozen=True, slots=True)
class StageCounts:
    edited: int = 0  # timestamps x conditions the editor was run on
    cached: int = 0  # found in the table under the same key, files present: not edited again
    rejected: int = 0  # failed the gate on every attempt (this run's edits only)
    retried: int = 0  # needed more than one attempt
    edit_seconds: float = 0.0  # inside the editor
    gate_seconds: float = 0.0  # inside the geometry gate, the sources' side included
    seconds: float = 0.0  # the whole stage, decode, gate and writes included

    def __add__(self, other: "StageCounts") -> "StageCounts":
        return StageCounts(*(a + b for a, b in zip(asdict(self).values(), asdict(other).values())))


def edit_root(editor: ImageEditor, settings: AugmentSettings) -> str:
    """The folder (under <catalog>/augmented/) of one editor configuration: everything that decides its pixels, so a
    changed editor, prompt, seed or gate writes beside the old files and every table version keeps its images."""
    return f"{editor.name}-" + stable_hash(editor.fingerprint(), settings.seed, settings.retries,
                                           settings.jpeg_quality, asdict(settings.gate), length=12)


def edit_key(source_digests: list[str], condition: str, editor: ImageEditor, settings: AugmentSettings) -> str:
    return stable_hash(source_digests, condition, edit_root(editor, settings), length=32)


def _decode(data: bytes, path: Path) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ClapError(f"cannot decode camera image {path}; expected a JPEG")
    return img


def _encode(img: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return buf.tobytes()


def _worst(scores: list[GateScores]) -> tuple[float | None, float | None, str]:
    shifts = [s.corner_shift_px for s in scores if s.corner_shift_px is not None and np.isfinite(s.corner_shift_px)]
    recalls = [s.min_tile_edge_recall for s in scores
               if s.min_tile_edge_recall is not None and np.isfinite(s.min_tile_edge_recall)]
    reasons = "; ".join(f"{cam}: {s.reason}" for cam, s in zip(EDITED_CAMERAS, scores) if not s.passed)
    return (max(shifts) if shifts else None), (min(recalls) if recalls else None), reasons


def _plain(value):
    """A table cell as Arrow takes it: pandas' missing values as None, nested arrays as lists."""
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value]
    if isinstance(value, float) and np.isnan(value):
        return None
    if value is pd.NA or value is pd.NaT:
        return None
    return value.item() if isinstance(value, np.generic) else value


def _files_present(base: Path, row) -> bool:
    """Every edited camera of ``row`` is on disk with the bytes the row recorded (a file a crash or a full disk
    left short is edited again, not trusted)."""
    for c in EDITED_CAMERAS:
        path, digest = getattr(row, c), getattr(row, f"{c}_sha256")
        if not isinstance(path, str) or not isinstance(digest, str) or not (base / path).is_file():
            return False
        if bytes_digest((base / path).read_bytes()) != digest:
            return False
    return True


def local_edit_base(catalog_root: str | Path) -> Path:
    """The folder edited images live in, <catalog>/augmented/: a local folder, so far. An object-store catalog
    refuses the stage rather than writing beside a path that only looks like its root."""
    if "://" in str(catalog_root):
        raise ClapError(f"augmentation writes its edited images under <catalog>/{AUGMENTED_ROOT}/ on a local file "
                        f"system, and the catalog at {catalog_root} is on an object store; run augmentation "
                        "against a local catalog, or leave it out (augment: null in refresh.yaml)")
    return Path(catalog_root) / AUGMENTED_ROOT


def augment_frames(catalog_root: str | Path, sources: pd.DataFrame, editor: ImageEditor, settings: AugmentSettings,
                   previous: pd.DataFrame, advance: Callable[[int], None] | None = None
                   ) -> tuple[list[dict], StageCounts]:
    """Edit ``sources`` (rows of ``edit_sources``) into every condition of ``settings``; returns the rows for the
    ``augmented_frames`` table and the counts. ``previous``: the table's current rows of this editor (the cache)."""
    t_start = time.perf_counter()
    base = local_edit_base(catalog_root)
    root = edit_root(editor, settings)
    known = {} if previous.empty else {k: r for k, r in zip(previous.edit_key, previous.itertuples(index=False))}
    instructions_hash = editor.instructions_digest if editor.reads_instructions else None
    rows: list[dict] = []
    counts = StageCounts()
    for src in sources.itertuples(index=False):
        paths = {c: under_root(src.sensor_root, getattr(src, c), f"frame {src.token} of log {src.log_name}, {c}")
                 for c in EDITED_CAMERAS}
        try:
            raw = {c: p.read_bytes() for c, p in paths.items()}
        except FileNotFoundError as exc:
            raise ClapError(f"frame {src.token} of log {src.log_name}: camera file {exc.filename} is missing; "
                            "re-ingest the logs") from None
        digests = [bytes_digest(raw[c]) for c in EDITED_CAMERAS]
        images = refs = None
        inherited = {f: _plain(getattr(src, f)) for f in INHERITED}
        for condition in settings.conditions:
            key = edit_key(digests, condition, editor, settings)
            old = known.get(key)
            if old is not None and (old.status == "rejected" or _files_present(base, old)):
                rows.append({**{k: _plain(v) for k, v in old._asdict().items()}, **inherited, "edit_seconds": 0.0})
                counts += StageCounts(cached=1)
                continue
            gate_seconds = 0.0
            if images is None:
                images = [_decode(raw[c], paths[c]) for c in EDITED_CAMERAS]
                t0 = time.perf_counter()
                refs = [reference(i, settings.gate) for i in images]  # once for every condition and retry
                gate_seconds += time.perf_counter() - t0
            seconds, attempt = 0.0, 0
            for attempt in range(settings.retries + 1):
                preset = draw_preset(condition, src.token, settings.seed, attempt)
                t0 = time.perf_counter()
                edited = editor.edit(images, preset, preset.image_seeds(len(images)))
                seconds += time.perf_counter() - t0
                if len(edited) != len(images) or any(e.shape != i.shape for e, i in zip(edited, images)):
                    raise ClapError(f"editor {editor.name} returned {[e.shape for e in edited]} for frame "
                                    f"{src.token}; expected the source sizes {[i.shape for i in images]}")
                t0 = time.perf_counter()
                scores = [check_against(r, e, settings.gate) for r, e in zip(refs, edited)]
                gate_seconds += time.perf_counter() - t0
                if all(s.passed for s in scores):
                    break
            kept = all(s.passed for s in scores)
            folder = root if kept else f"{root}/rejected"
            rel = {c: f"{folder}/{src.split}/{suffixed(getattr(src, c), condition)}" for c in EDITED_CAMERAS}
            # the row's split and camera path name the file: checked here, whatever ingestion let through
            for c in EDITED_CAMERAS:
                under_root(base / folder, rel[c].removeprefix(f"{folder}/"), f"frame {src.token} of log "
                           f"{src.log_name}, {c} edit")
            written = {}
            for c, img in zip(EDITED_CAMERAS, edited):
                jpeg = _encode(img, settings.jpeg_quality)
                atomic_write_bytes(base / rel[c], jpeg, point="augment:edit",
                                   what=f"the {condition} edit of {c.upper()} of frame {src.token}")
                written[f"{c}_sha256"] = bytes_digest(jpeg)
            shift, recall, reason = _worst(scores)
            rows.append({
                **inherited, "condition": condition, "preset_json": preset.to_json(), "attempt": attempt,
                "editor": editor.name, "model": editor.model, "editor_fingerprint": editor.fingerprint(),
                "instructions_hash": instructions_hash, "seed": settings.seed, "edit_key": key,
                "status": "kept" if kept else "rejected", "corner_shift_px": shift, "min_tile_edge_recall": recall,
                "gate_reason": "" if kept else reason, "edit_root": root, **rel, **written,
                **{f"source_{c}": getattr(src, c) for c in EDITED_CAMERAS}, "edit_seconds": seconds,
            })
            counts += StageCounts(edited=1, rejected=int(not kept), retried=int(attempt > 0), edit_seconds=seconds,
                                  gate_seconds=gate_seconds)
        if advance is not None:
            advance(1)
    return rows, StageCounts(**{**asdict(counts), "seconds": time.perf_counter() - t_start})

