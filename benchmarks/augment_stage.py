"""The augmentation stage against the bare editor on a world's frames (issue 17).

Four ways over the same frames and conditions, measured in one process one after another:
1. the editor alone: ``editor.edit`` on images already decoded (what the editor costs);
2. a plain script: read each camera file, edit, encode and write the JPEGs (what a user would write by hand);
3. the stage's own function, ``augment_frames``, without Prefect (presets, source digests, the geometry gate,
   retries, atomic writes), with the time inside the editor and inside the gate counted apart;
4. the stage: ``augment_flow`` on an empty table, through Prefect (staged shards and one Delta commit too); then its
   rerun, which edits nothing.

Usage: python -m benchmarks.augment_stage --catalog DIR [--roadblocks N] [--editor classical]
The catalog must hold an ingested world with an oracle partition (a `clap demo` catalog); the stage writes into a
copy of it under --scratch, never into the catalog itself.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    from benchmarks.partition_pipeline import quiet_prefect_env

    quiet_prefect_env()
    parser = argparse.ArgumentParser()
    parser.add_argument("--catalog", type=Path, required=True)
    parser.add_argument("--roadblocks", type=int, default=None, help="the first N scenario roadblocks (all: None)")
    parser.add_argument("--editor", default="classical")
    parser.add_argument("--scratch", type=Path, default=None)
    parser.add_argument("--splits", default="trainval,test")
    args = parser.parse_args(argv)

    import cv2
    import pandas as pd

    from clap.augment.editors import EditorSpec, make_editor
    from clap.augment.presets import draw_preset
    from clap.augment.settings import EDITED_CAMERAS, AugmentSettings
    from clap.augment.sources import edit_sources, roadblocks_with_labels
    from clap.catalog import Catalog
    from flows.augment import augment_flow

    cv2.setNumThreads(1)  # one core for each way: the ratio is what is reported
    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="clap-bench-augment-"))
    work = scratch / "catalog"
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(args.catalog, work, ignore=shutil.ignore_patterns("augmented"))
    cat = Catalog(work)
    splits = tuple(args.splits.split(","))
    settings = AugmentSettings()
    spec = EditorSpec(args.editor)
    editor = make_editor(spec)
    roadblocks = roadblocks_with_labels(cat, "oracle", "trainval")[: args.roadblocks]
    sources = [edit_sources(cat, s, roadblocks, "oracle") for s in splits]
    n_frames = sum(len(s) for s in sources)

    # 1 and 2: the bare editor, and a hand-written loop around it
    images, paths = [], []
    for df in sources:
        for row in df.itertuples(index=False):
            p = [Path(row.sensor_root) / getattr(row, c) for c in EDITED_CAMERAS]
            paths.append((row.token, p))
            images.append((row.token, [cv2.imread(str(x)) for x in p]))
    t0 = time.perf_counter()
    for token, imgs in images:
        for condition in settings.conditions:
            preset = draw_preset(condition, token, settings.seed)
            editor.edit(imgs, preset, preset.image_seeds(len(imgs)))
    bare = time.perf_counter() - t0
    out_dir = scratch / "plain"
    t0 = time.perf_counter()
    for token, p in paths:
        imgs = [cv2.imread(str(x)) for x in p]
        for condition in settings.conditions:
            preset = draw_preset(condition, token, settings.seed)
            for k, img in enumerate(editor.edit(imgs, preset, preset.image_seeds(len(imgs)))):
                target = out_dir / condition / f"{token}_{k}.jpg"
                target.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(target), img, [cv2.IMWRITE_JPEG_QUALITY, settings.jpeg_quality])
    plain = time.perf_counter() - t0

    # 3: the stage's function alone, writing beside the catalog
    from clap.augment.stage import augment_frames

    t0 = time.perf_counter()
    direct = [augment_frames(scratch / "direct", df, editor, settings, pd.DataFrame())[1] for df in sources]
    in_process = time.perf_counter() - t0
    gate_s, edit_s = sum(c.gate_seconds for c in direct), sum(c.edit_seconds for c in direct)

    # 4: the stage, then its rerun
    t0 = time.perf_counter()
    run = augment_flow(str(work), spec, settings, splits, tuple(roadblocks), "oracle", show_progress=False)
    stage = time.perf_counter() - t0
    t0 = time.perf_counter()
    rerun = augment_flow(str(work), spec, settings, splits, tuple(roadblocks), "oracle", show_progress=False)
    again = time.perf_counter() - t0
    edits = n_frames * len(settings.conditions)
    result = {
        "date": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC", "machine": platform.node(),
        "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "editor": editor.name,
        "frames": n_frames, "edits": edits, "roadblocks": len(roadblocks), "image_size": list(images[0][1][0].shape),
        "bare_editor_s": bare, "plain_loop_s": plain, "stage_s": stage, "stage_in_editor_s": run.counts.edit_seconds,
        "rerun_s": again, "rerun_edited": rerun.counts.edited, "rejected": run.counts.rejected,
        "stage_vs_bare_editor": stage / bare, "stage_vs_plain_loop": stage / plain,
        "in_process_s": in_process, "in_process_editor_s": edit_s, "in_process_gate_s": gate_s,
        "in_process_vs_bare_editor": in_process / bare,
        # what the stage adds besides the editor and the gate (reads, digests, rows, atomic writes), over the editor
        "in_process_less_gate_vs_editor": (in_process - gate_s) / edit_s,
        "gate_vs_editor": gate_s / edit_s,
        "ms_per_edit": {"bare": 1000 * bare / edits, "plain": 1000 * plain / edits, "stage": 1000 * stage / edits},
    }
    print(json.dumps(result, indent=1))
    (scratch / "augment_stage.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
