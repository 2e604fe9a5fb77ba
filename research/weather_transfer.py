"""Why `clap_aug` keeps its gain on edited frames but mostly not on the world's own rain and dusk (issue 17), on
validation data only: each scenario roadblock's held-out trainval traversal, never the test split.

1. The world's own rain and dusk are rendered for the trainval frames too (the test split's already are).
2. `frozen`, `clap` and `clap_aug` train on the validation protocol's train role (clap_aug adds the role's kept
   classical edits) and are scored on the held-out traversal in all five views, as Table 3 scores the test split.
3. The frozen planner's features of the held-out frames in each view: how far each shift moves them, and whether the
   editor moves them the way the world's weather does (cosine of the mean shifts, per frame and pooled). If the two
   shifts point different ways, a prompt made robust to one has no reason to be robust to the other.

Usage: python -m research.weather_transfer --world DIR --catalog DIR [--seeds 1] [--out FILE.json]
The catalog must hold the world ingested, a planner and the classical editor's trainval edits (augment_table3 does
all three).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

VIEWS = ("clear", "rain/edited", "dusk/edited", "rain/world", "dusk/world")
METHODS = ("frozen", "clap", "clap_aug")


def features(model, data, layer: int, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """(N, d) readout and visual-row means of the frozen planner at ``layer``."""
    import torch

    out_r, out_v = [], []
    with torch.no_grad():
        for start in range(0, len(data), batch):
            idx = np.arange(start, min(start + batch, len(data)))
            o = model.run(model.embed(model.inputs(data, idx)), layer=layer)
            out_r.append(o.readout.float().cpu().numpy())
            out_v.append(o.visual.float().cpu().numpy())
    return np.concatenate(out_r), np.concatenate(out_v)


def shift_stats(clear: np.ndarray, edited: np.ndarray, world: np.ndarray) -> dict[str, float]:
    """How the editor's and the world's shifts of the same frames compare (rows aligned by token)."""
    de, dw = edited - clear, world - clear
    spread = float(np.linalg.norm(clear - clear.mean(0), axis=1).mean())  # how far frames sit from their mean
    me, mw = de.mean(0), dw.mean(0)
    per_frame = (de * dw).sum(1) / (np.linalg.norm(de, axis=1) * np.linalg.norm(dw, axis=1) + 1e-12)
    return {
        "frames": int(len(clear)),
        "edit_shift_over_spread": float(np.linalg.norm(de, axis=1).mean()) / spread,
        "world_shift_over_spread": float(np.linalg.norm(dw, axis=1).mean()) / spread,
        "edit_to_world_over_world_shift": float(np.linalg.norm(edited - world, axis=1).mean()
                                                / np.linalg.norm(dw, axis=1).mean()),
        "cos_mean_shifts": float(me @ mw / (np.linalg.norm(me) * np.linalg.norm(mw) + 1e-12)),
        "cos_per_frame_mean": float(per_frame.mean()),
    }


def main(argv: list[str] | None = None) -> None:
    from benchmarks.partition_pipeline import quiet_prefect_env

    quiet_prefect_env()
    parser = argparse.ArgumentParser()
    parser.add_argument("--world", type=Path, required=True)
    parser.add_argument("--catalog", type=Path, required=True)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)

    from clap.catalog import Catalog
    from clap.evaluate.summary import condition_means, read_evaluation
    from clap.methods.settings import ClapSettings
    from clap.partition.frames import load_frames, read_partition, roadblocks_of
    from clap.planner.artifacts import latest_planner
    from clap.planner.data import ImageView, NoImagesError
    from clap.planner.loading import load_backbone
    from clap.sim.weather import render_weather
    from flows.train import clap_flow
    from tasks.train import build_partition

    catalog, world = str(args.catalog.resolve()), args.world.resolve()
    cat = Catalog(catalog)
    planner = latest_planner(cat)
    oracle, geofence = str(world / "oracle" / "labels.parquet"), str(world / "maps" / "roadblocks.geojson")
    t0 = time.perf_counter()
    weather = render_weather(world, ("rain", "dusk"), ("trainval",), show_progress=False)
    print(f"world weather for trainval: {weather.written} written, {time.perf_counter() - t0:.0f} s", flush=True)

    t0 = time.perf_counter()
    run = clap_flow(catalog, planner, oracle, geofence, METHODS, tuple(range(args.seeds)), ClapSettings(),
                    protocol="validation", show_progress=False, eval_views=VIEWS)
    print(f"validation jobs: {len(run.job_states)} ({run.trained} trained), {time.perf_counter() - t0:.0f} s",
          flush=True)
    cols = condition_means(read_evaluation(cat, "val", planner.backbone_hash, view=None))

    pv = build_partition.fn(catalog, oracle)
    vv = cat.version("validation_split")
    model = load_backbone(cat, planner)
    layer = ClapSettings().layer
    shifts: dict[str, dict[str, dict[str, float]]] = {}
    for rb in roadblocks_of(read_partition(cat, pv)):
        per_view = {}
        for label in VIEWS:
            try:
                frames = load_frames(cat, model.cameras, pv, [rb], "eval", "validation", vv,
                                     view=ImageView.parse(label))
            except NoImagesError:  # every edit of this roadblock's held-out frames rejected: no pairs to compare
                per_view[label] = {}
                continue
            r, v = features(model, frames.data, layer)
            per_view[label] = {t: (r[i], v[i], bool(frames.challenging[i])) for i, t in enumerate(frames.data.tokens)}
        for condition in ("rain", "dusk"):
            tokens = [t for t in per_view["clear"] if t in per_view[f"{condition}/edited"]
                      and t in per_view[f"{condition}/world"]]
            for name, k in (("readout", 0), ("visual", 1)):
                for subset, keep in (("hard", True), ("normal", False)):
                    ts = [t for t in tokens if per_view["clear"][t][2] == keep]
                    if len(ts) < 2:
                        continue
                    stack = lambda view: np.stack([per_view[view][t][k] for t in ts])  # noqa: E731
                    shifts.setdefault(f"{condition} {name} {subset}", {})[rb] = shift_stats(
                        stack("clear"), stack(f"{condition}/edited"), stack(f"{condition}/world"))

    print("\n## Table 3 on the held-out traversal (validation protocol), mean over seeds\n")
    print("| method | " + " | ".join(f"hard {c}" for c in cols) + " | " + " | ".join(f"normal {c}" for c in cols) + " |")
    print("|---|" + "---|" * (2 * len(cols)))
    for m in METHODS:
        cells = [f"{cols[c][m]['hard']:.3f}" if m in cols[c] else "-" for c in cols]
        cells += [f"{cols[c][m]['normal']:.3f}" if m in cols[c] else "-" for c in cols]
        print(f"| {m} | " + " | ".join(cells) + " |")

    print("\n## The frozen planner's features under each shift (held-out frames; frame-weighted over roadblocks)\n")
    print("| shift, features, frames | frames | edit shift / spread | world shift / spread | edit-to-world / world "
          "shift | cos of the mean shifts | mean per-frame cos |")
    print("|---|---|---|---|---|---|---|")
    summary = {}
    for key, per_rb in shifts.items():
        w = np.array([s["frames"] for s in per_rb.values()], float)
        mean = {f: float(np.average([s[f] for s in per_rb.values()], weights=w))
                for f in next(iter(per_rb.values())) if f != "frames"}
        summary[key] = {"frames": int(w.sum()), **mean}
        print(f"| {key} | {int(w.sum())} | {mean['edit_shift_over_spread']:.2f} | {mean['world_shift_over_spread']:.2f}"
              f" | {mean['edit_to_world_over_world_shift']:.2f} | {mean['cos_mean_shifts']:+.2f} | "
              f"{mean['cos_per_frame_mean']:+.2f} |")
    result = {"planner": planner.backbone_hash, "seeds": args.seeds, "table3_val": cols, "shifts": summary,
              "shifts_per_roadblock": shifts}
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
