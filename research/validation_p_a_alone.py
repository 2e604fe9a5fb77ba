"""Research on the validation split: what does CLAP's P_A alone do to the frozen planner's trajectories?

P_A stays in the deployed splice [P_A, P_B], so whatever P_A does by itself P_B
has to undo. For every scenario roadblock this runs `clap`'s stage 1 on the
validation split's train role (optionally with ``stage1_keep``) and scores the
held-out traversal (val role) with P_A alone (P_B's rows left out, positions
kept), with the untrained P_A stage 1 starts from, and frozen. Test frames are
never read.

Usage: python -m research.validation_p_a_alone --workdir demo_data [--seed 0] [--stage1-keep 0,1]
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stage1-keep", default="0")
    args = parser.parse_args()

    import dataclasses

    import torch

    from research.engine import initial_p_a, train_p_a
    from research.validation_frames import clap_settings, validation_setup

    setup = validation_setup(args.workdir)
    model = setup.model
    base = clap_settings(args.seed)
    keeps = [float(x) for x in args.stage1_keep.split(",")]
    print(setup.header(f"clap's stage 1, seed {args.seed}; held-out traversal ADE (hard / normal) with P_A alone "
                       "against frozen"))

    def ade(traj, future):
        return torch.linalg.norm(traj[..., :2] - future[..., :2], dim=-1).mean(dim=-1)

    arms = ["frozen", "P_A untrained", *[f"P_A, stage1_keep {k:g}" for k in keeps]]
    sums = {(arm, kind): [0.0, 0] for arm in arms for kind in ("hard", "normal")}
    print("\n| roadblock | " + " | ".join(arms) + " |")
    print("|" + "---|" * (len(arms) + 1))
    for rb in setup.roadblocks:
        train, held = setup.inputs(rb)
        slot_b = torch.zeros(1, base.n, model.d_model)
        prompts = {"P_A untrained": initial_p_a(model, train, base)}
        for k in keeps:
            s = dataclasses.replace(base, stage1_keep=k)
            prompts[f"P_A, stage1_keep {k:g}"] = train_p_a(model, train, s)[0]
        cells = []
        with torch.no_grad():
            for arm in arms:
                if arm == "frozen":
                    traj = model.run(held.emb, [], layer=base.layer, cache=held.cache).trajectory
                else:
                    traj = model.run(held.emb, [prompts[arm], slot_b], layer=base.layer, dropped_prompts=(1,),
                                     cache=held.cache).trajectory
                e = ade(traj, held.future)
                cell = []
                for kind, which in (("hard", held.challenging), ("normal", ~held.challenging)):
                    sums[(arm, kind)][0] += e[which].sum().item()
                    sums[(arm, kind)][1] += int(which.sum())
                    cell.append(f"{e[which].mean().item():.2f}" if which.any() else "-")
                cells.append(" / ".join(cell))
        print(f"| {rb} | " + " | ".join(cells) + " |", flush=True)
    mean = {key: total / max(n, 1) for key, (total, n) in sums.items()}
    print("| all, against frozen | " + " | ".join(
        f"{mean[(arm, 'hard')] / mean[('frozen', 'hard')]:.2f}x / "
        f"{mean[(arm, 'normal')] / mean[('frozen', 'normal')]:.2f}x" for arm in arms) + " |")


if __name__ == "__main__":
    main()
