"""The classical editor's and the geometry gate's speed on one core (goal: editor >= 25 frames/s per core at
1920x1080, averaged over rain and dusk; design.md "Classical augmentation and geometry").

Renders world frames with the world's own renderer (the demo world, seed 3, the four rendered cameras of frames
spread over its trainval logs), then, with OpenCV on one thread and the images in memory (JPEG decode and encode
are not counted), times ``ClassicalEditor.edit`` per camera image and ``check_geometry`` per (source, edit) pair,
one preset per frame and condition. Times are medians over the images (a background load on a shared machine
lifts the mean more than the median); means are printed beside them.

Usage: python -m benchmarks.augment_editor [--frames 8] [--sizes 1920x1080,128x72] [--json PATH] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from datetime import datetime, timezone
from pathlib import Path

SEED = 3


def world_frames(width: int, height: int, n_frames: int) -> list[list]:
    """The four rendered cameras (decoded JPEGs, as the world writes them) of ``n_frames`` frames of the demo world,
    spread over its trainval logs."""
    from clap.sim.presets import preset
    from clap.sim.world import RENDERED, _world, frame_cameras, plan_logs

    world_preset = preset("demo", width, height)
    plans = [p for p in plan_logs(world_preset, SEED, _world(world_preset, SEED)) if p.split == "trainval"]
    frames = []
    for k in range(n_frames):
        plan = plans[(k * 7) % len(plans)]
        cameras = frame_cameras(world_preset, SEED, plan, (k * 11 + 5) % 40)  # a drive is 50-60 frames
        frames.append([cameras[c] for c in RENDERED])
    return frames


def measure(frames: list[list], conditions: tuple[str, ...] = ("rain", "dusk")) -> dict:
    """Per condition: the editor's and the gate's milliseconds per camera image, and how many edits the gate kept."""
    from clap.augment.classical import ClassicalEditor
    from clap.augment.geometry_gate import GeometryGateSettings, check_geometry
    from clap.augment.presets import draw_preset

    editor, gate = ClassicalEditor(), GeometryGateSettings()
    editor.edit(frames[0][:1], draw_preset("rain", "warm-up", SEED), [0])  # first-call costs out of the timing
    out = {}
    for condition in conditions:
        edit_ms, gate_ms, kept = [], [], 0
        for k, cameras in enumerate(frames):
            p = draw_preset(condition, f"frame-{k}", SEED)
            for image, seed in zip(cameras, p.image_seeds(len(cameras))):
                t0 = time.perf_counter()
                edited = editor.edit([image], p, [seed])[0]
                t1 = time.perf_counter()
                scores = check_geometry(image, edited, gate)
                t2 = time.perf_counter()
                edit_ms.append(1e3 * (t1 - t0))
                gate_ms.append(1e3 * (t2 - t1))
                kept += scores.passed
        out[condition] = {
            "images": len(edit_ms),
            "edit_ms_median": statistics.median(edit_ms), "edit_ms_mean": statistics.mean(edit_ms),
            "gate_ms_median": statistics.median(gate_ms), "gate_ms_mean": statistics.mean(gate_ms),
            "gate_kept": kept,
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=8, help="world frames per size (four cameras each)")
    parser.add_argument("--sizes", default="1920x1080,128x72", help="comma-separated WIDTHxHEIGHT")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    parser.add_argument("--quick", action="store_true", help="one frame per size")
    args = parser.parse_args(argv)
    if args.quick:
        args.frames = 1

    import cv2

    cv2.setNumThreads(1)  # frames per second per core: OpenCV must not spread one edit over several
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",") if s]
    results = {}
    for width, height in sizes:
        results[f"{width}x{height}"] = measure(world_frames(width, height, args.frames))

    print(f"Classical editor and geometry gate, one OpenCV thread, images in memory; median (mean) over "
          f"{args.frames} frames x 4 cameras per size")
    print("| size | condition | editor ms/frame | editor frames/s/core | gate ms/image | gate kept |")
    print("|---|---|---|---|---|---|")
    for size, by_condition in results.items():
        for condition, r in by_condition.items():
            print(f"| {size} | {condition} | {r['edit_ms_median']:.1f} ({r['edit_ms_mean']:.1f}) | "
                  f"{1e3 / r['edit_ms_median']:.0f} | {r['gate_ms_median']:.1f} ({r['gate_ms_mean']:.1f}) | "
                  f"{r['gate_kept']}/{r['images']} |")
        mean_ms = statistics.mean(r["edit_ms_median"] for r in by_condition.values())
        print(f"| {size} | rain and dusk, averaged | {mean_ms:.1f} | {1e3 / mean_ms:.0f} | | |")
    doc = {
        "benchmark": "augment_editor", "frames": args.frames, "results": results,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "opencv": cv2.__version__,
                    "load_average": os.getloadavg()},
        "recorded_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return doc


if __name__ == "__main__":
    main()
