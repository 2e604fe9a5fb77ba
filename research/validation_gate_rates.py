"""Research on the validation split: how often `clap`'s gate accepts training frames against held-out ones.

For every scenario roadblock, runs `clap`'s stage 1 on the validation split's
train role, fits its gate on those frames for several L2 penalties, and prints
the share of hard and normal frames it accepts on the frames it was fitted on
and on the held-out traversal (val role). Stage 2 trains on the frames the gate
accepts in-sample, deployment sees the held-out rates. Test frames are never read.

Usage: python -m research.validation_gate_rates --workdir demo_data [--seed 0] [--l2 0.01,0.1,1]
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--l2", default="0.01,0.1,1")
    parser.add_argument("--thresholds", default="0.5,0.9")
    args = parser.parse_args()

    from clap.train.gate import fit_gate
    from research.engine import stage1_features, train_p_a
    from research.validation_frames import clap_settings, validation_setup

    setup = validation_setup(args.workdir)
    model = setup.model
    settings = clap_settings(args.seed)
    penalties = [float(x) for x in args.l2.split(",")]
    thresholds = [float(x) for x in args.thresholds.split(",")]
    print(setup.header(f"clap's stage 1, seed {args.seed}; share of frames the gate accepts, on its training "
                       "frames (train role) and on the held-out traversal (val role)"))

    def share(p, which, t):
        return f"{(p[which] > t).float().mean().item():.0%}" if which.any() else "-"

    header = " | ".join(f"{kind} p>{t}" for t in thresholds for kind in ("hard", "normal"))
    print(f"\n| roadblock | frames train (hard) / val (hard) | gate L2 | train: {header} | val: {header} |")
    print("|" + "---|" * (3 + 4 * len(thresholds)))
    totals: dict[tuple, list[float]] = {}
    for rb in setup.roadblocks:
        train, held = setup.inputs(rb)
        p_a, _ = train_p_a(model, train, settings)
        f_train, f_held = stage1_features(model, train, p_a, settings), stage1_features(model, held, p_a, settings)
        for l2 in penalties:
            gate = fit_gate(f_train, train.challenging, "stage1_suffix", l2=l2)
            p_train, p_held = gate.probability(f_train), gate.probability(f_held)
            cells = []
            for p, x in ((p_train, train), (p_held, held)):
                cells.append(" | ".join(f"{share(p, which, t)}" for t in thresholds
                                        for which in (x.challenging, ~x.challenging)))
                for t in thresholds:
                    for kind, which in (("hard", x.challenging), ("normal", ~x.challenging)):
                        key = ("train" if x is train else "val", l2, t, kind)
                        totals.setdefault(key, [0, 0])
                        totals[key][0] += int((p[which] > t).sum())
                        totals[key][1] += int(which.sum())
            print(f"| {rb} | {len(train)} ({int(train.challenging.sum())}) / {len(held)} "
                  f"({int(held.challenging.sum())}) | {l2:g} | {cells[0]} | {cells[1]} |", flush=True)
    for l2 in penalties:
        cells = [" | ".join(f"{totals[(role, l2, t, kind)][0] / max(totals[(role, l2, t, kind)][1], 1):.0%}"
                            for t in thresholds for kind in ("hard", "normal")) for role in ("train", "val")]
        print(f"| all (frame-weighted) | | {l2:g} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
