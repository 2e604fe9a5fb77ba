"""Why the gain does not carry over to other worlds (issue 15's diagnosis), per world and roadblock:

- what the frozen planner gets wrong on the hard frames: its error along the expert's path (signed: + means it runs
  ahead of the expert, too fast or braking too late) and across it (lateral offset), and its speed error at 4 s;
- how many training frames each roadblock has (the validation protocol's train role; test protocol: trainval);
- how far `clap`'s fitted prompt gets on its own training frames against the held-out ones;
- with ``--protocols validation,test``: whether a world's validation result predicts its test result.

Each (world, roadblock, method, protocol) is one job in a pool of worker processes; per-frame errors go to OUT.jsonl.

Usage: python -m research.diagnose_worlds --root DIR [--worlds 1,2,3,4] [--protocols validation] [--out F]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from research.worlds import DEV_WORLDS

DT = 0.5  # s between the 8 future poses


def path_errors(traj: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame: mean signed error along the expert's path (its heading at each pose), mean absolute error across
    it, and the speed error over the last step (m/s, predicted minus expert)."""
    e = traj[..., :2] - gt[..., :2]
    h = gt[..., 2]
    along = e[..., 0] * np.cos(h) + e[..., 1] * np.sin(h)
    cross = -e[..., 0] * np.sin(h) + e[..., 1] * np.cos(h)
    speed = lambda t: np.linalg.norm(t[:, -1, :2] - t[:, -2, :2], axis=-1) / DT  # noqa: E731
    return {"along": along.mean(-1), "abs_along": np.abs(along).mean(-1), "abs_cross": np.abs(cross).mean(-1),
            "speed_err": speed(traj) - speed(gt)}


def _job(args):
    import torch

    torch.set_num_threads(1)
    from clap.catalog import Catalog
    from clap.evaluate.predict import predict_frames
    from clap.jobs.run import OneClassError, PromptJob, check_both_classes
    from clap.methods.registry import METHODS
    from clap.methods.settings import ClapSettings
    from clap.partition.frames import load_frames
    from clap.planner.loading import load_backbone
    from clap.train.batching import prepare
    from clap.train.recipes import train_method

    world, cat_root, planner, rb, name, protocol, pv, vv = args
    catalog = Catalog(cat_root)
    model = load_backbone(catalog, planner)
    job = PromptJob(rb, name, 0, protocol)
    settings = job.settings(ClapSettings())
    frames = {which: load_frames(catalog, model.cameras, pv, [rb], which, protocol, vv) for which in ("train", "eval")}
    pset, seconds = None, 0.0
    if METHODS[name].recipe is not None:
        tr = frames["train"]
        idx = np.arange(len(tr))
        challenging, codes = tr.torch_labels(idx)
        inputs = prepare(model, model.inputs(tr.data, idx), tr.data.future, challenging, codes)
        t0 = time.perf_counter()
        try:  # the product's refusal of a one-class roadblock; the roadblock then stays frozen
            check_both_classes(job, METHODS[name].recipe, settings, challenging)
            pset = train_method(model, inputs, settings, METHODS[name].recipe)
        except OneClassError as e:
            print(f"  world {world} {rb} {name} {protocol}: not trainable ({e}); frozen there", flush=True)
        seconds = time.perf_counter() - t0
    rows = []
    for which, fr in frames.items():
        pred = predict_frames(model, fr.data, pset, settings.layer)
        errs = path_errors(pred.trajectory, fr.data.future.numpy().astype(np.float64))
        for i in range(len(fr)):
            rows.append({"world": world, "roadblock": rb, "method": name, "protocol": protocol, "frames": which,
                         "challenging": bool(fr.challenging[i]), "phase": str(fr.phase[i]),
                         "ade": float(pred.ade[i]), **{k: float(v[i]) for k, v in errs.items()}})
    return rows, seconds


def summarise(rows: list[dict]) -> None:
    import pandas as pd

    df = pd.DataFrame(rows)
    key = ["world", "roadblock", "protocol", "frames"]
    hard = df[df.challenging]
    frozen = hard[hard.method == "frozen"]
    print("\n## The frozen planner on the held-out hard frames (validation: the held-out traversal)\n")
    print("| world | roadblock | protocol | hard frames (train / held out) | normal (train / held out) | ADE | along, "
          "signed | frames ahead of the expert | along, abs | across, abs | speed error at 4 s, signed / abs |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    counts = df[df.method == "frozen"].groupby(key + ["challenging"]).size()
    for (w, rb, prot), g in frozen[frozen.frames == "eval"].groupby(["world", "roadblock", "protocol"]):
        n = lambda which, c: counts.get((w, rb, prot, which, c), 0)  # noqa: E731
        print(f"| {w} | {rb} | {prot} | {n('train', True)} / {n('eval', True)} | {n('train', False)} / "
              f"{n('eval', False)} | {g.ade.mean():.2f} | {g.along.mean():+.2f} | {(g.along > 0).mean():.0%} | "
              f"{g.abs_along.mean():.2f} | {g.abs_cross.mean():.2f} | {g.speed_err.mean():+.2f} / "
              f"{g.speed_err.abs().mean():.2f} |")
    print("\n## `clap` against frozen: on its own training frames and on the held-out ones (hard / normal ratios)\n")
    print("| world | roadblock | protocol | train hard | held-out hard | train normal | held-out normal | "
          "held-out hard: along abs / across abs vs frozen |")
    print("|---|---|---|---|---|---|---|---|")
    m = df.groupby(key + ["method", "challenging"]).agg(ade=("ade", "mean"), abs_along=("abs_along", "mean"),
                                                        abs_cross=("abs_cross", "mean"))
    for (w, rb, prot) in sorted({k[:3] for k in m.index if k[4] == "clap"}):
        def r(which, c, col="ade"):
            try:
                return m.loc[(w, rb, prot, which, "clap", c), col] / m.loc[(w, rb, prot, which, "frozen", c), col]
            except KeyError:
                return float("nan")
        print(f"| {w} | {rb} | {prot} | {r('train', True):.2f} | {r('eval', True):.2f} | {r('train', False):.2f} | "
              f"{r('eval', False):.2f} | {r('eval', True, 'abs_along'):.2f} / {r('eval', True, 'abs_cross'):.2f} |")
    print("\n## Per world, frame-weighted over roadblocks (clap vs frozen)\n")
    print("| world | protocol | train hard | held-out hard | held-out normal | next to an event |")
    print("|---|---|---|---|---|---|")
    for (w, prot), g in df.groupby(["world", "protocol"]):
        def ratio(sel):
            a = g[sel & (g.method == "clap")].ade.mean()
            b = g[sel & (g.method == "frozen")].ade.mean()
            return a / b
        near = g.phase.isin(["before", "after"]) & ~g.challenging
        print(f"| {w} | {prot} | {ratio((g.frames == 'train') & g.challenging):.3f} | "
              f"{ratio((g.frames == 'eval') & g.challenging):.3f} | {ratio((g.frames == 'eval') & ~g.challenging):.3f}"
              f" | {ratio((g.frames == 'eval') & near):.3f} |")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--worlds", default=",".join(map(str, DEV_WORLDS)))
    parser.add_argument("--protocols", default="validation")
    parser.add_argument("--methods", default="frozen,clap")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True, help="per-frame rows as JSON lines (rewritten)")
    parser.add_argument("--summarise-only", action="store_true", help="read OUT and print the tables")
    args = parser.parse_args()
    if args.summarise_only:
        summarise([json.loads(line) for line in args.out.read_text().splitlines()])
        return
    from research.multiworld import world_inputs

    work = []
    for w in (int(x) for x in args.worlds.split(",")):
        cat, planner, pv, vv, rbs = world_inputs(args.root, w)
        work += [(w, cat, planner, rb, name, prot, pv, vv) for prot in args.protocols.split(",")
                 for name in args.methods.split(",") for rb in rbs]
    # the trained jobs first, so the pool is not left with one long job at its end
    work.sort(key=lambda a: a[4] == "frozen")
    rows, t0 = [], time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        for i, (r, sec) in enumerate(pool.map(_job, work), 1):
            rows += r
            print(f"  [{i}/{len(work)}] {work[i - 1][0]} {work[i - 1][3]} {work[i - 1][4]} {work[i - 1][5]}: "
                  f"{sec:.0f} s", flush=True)
    print(f"{len(work)} jobs in {time.perf_counter() - t0:.0f} s")
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(args.out)
    summarise(rows)


if __name__ == "__main__":
    main()
