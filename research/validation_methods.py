"""Research on the validation split: method variants trained on the train role, scored on the held-out traversal.

Each variant is a training recipe (clap.methods.registry.RECIPES) plus settings overrides in the flat vocabulary of
the rounds that named them (research.engine.from_flat reads it); every variant gets the same budget unless its
overrides say otherwise.
Runs the jobs in worker processes (two at a time), prints hard / normal ADE on the
validation frames relative to frozen, and, for gated variants, the gate's hit rates.
Test frames are never read.

Usage: python -m research.validation_methods --workdir demo_data --variants NAME[,NAME...] [--seeds 0]
       python -m research.validation_methods --list
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

from clap.methods.registry import METHODS
from clap.methods.settings import AdapterSettings, GateSettings, MixtureSettings

LR = {"lr": 1e-2}
# the presets round 10 fixed, the baseline rounds 11-14 vary (lr 1e-2, batch 8, init 0.1, gate p > 0.9; normalised h
# for CLAP)
ROUND10 = {"clap": ("clap_paper", {**LR, "batch_size": 8, "normalise_h": True, "init_scale": 0.1, "apply_rule": "gate",
                                   "gate_threshold": 0.9}),
           "soft_prompt_gated": ("soft_prompt", {**LR, "batch_size": 8, "init_scale": 0.1, "apply_rule": "gate",
                                                 "gate_threshold": 0.9})}
ROUND9 = {"clap": ("clap_paper", {**LR, "batch_size": 8, "normalise_h": True, "apply_rule": "gate"}),
          "soft_prompt_gated": ("soft_prompt", {**LR, "batch_size": 8, "apply_rule": "gate"})}
# the presets round 14 fixed (round 10's plus stage 2 on the gate's frames, and the hinge for CLAP), which round 15
# varies
ROUND14 = {"clap": ("clap_paper", {**ROUND10["clap"][1], "stage2_frames": "gate_accepted", "dir_margin": 0.1}),
           "soft_prompt_gated": ("soft_prompt", {**ROUND10["soft_prompt_gated"][1], "stage2_frames": "gate_accepted"})}
# the presets round 20 fixed (round 14's plus P_A trained on in stage 2 for CLAP), which round 21 varies
_R20_CLAP = {**ROUND14["clap"][1], "stage2_p_a": "trained"}
ROUND20 = {"clap": ("clap_paper", _R20_CLAP), "soft_prompt_gated": ROUND14["soft_prompt_gated"],
           "clap_no_stage1": ("clap_paper_no_stage1", _R20_CLAP), "clap_random_dir": ("clap_paper_random_dir", _R20_CLAP)}
VARIANTS: dict[str, tuple[str, dict]] = {
    # the evaluated methods themselves (clap/methods/registry.py), on the run's default budget
    **{name: (spec.recipe, dict(spec.changes)) for name, spec in METHODS.items()
       if spec.recipe is not None and not spec.merged},
    "clap_paper": ("clap_paper", {}),
    "soft_prompt": ("soft_prompt", {}),
    "clap_lr1e-2": ("clap_paper", LR),
    "soft_lr1e-2": ("soft_prompt", LR),
    "clap_lr3e-2": ("clap_paper", {"lr": 3e-2}),
    "soft_lr3e-2": ("soft_prompt", {"lr": 3e-2}),
    "clap_rows8_lr1e-2": ("clap_paper", {**LR, "m": 8, "n": 8}),
    "soft_rows8_lr1e-2": ("soft_prompt", {**LR, "m": 8, "n": 8}),
    "clap_tokennorm_lr1e-2": ("clap_paper", {**LR, "init": "token_norm"}),
    "soft_tokennorm_lr1e-2": ("soft_prompt", {**LR, "init": "token_norm"}),
    "clap_scale0.1_lr1e-2": ("clap_paper", {**LR, "init_scale": 0.1}),
    "soft_scale0.1_lr1e-2": ("soft_prompt", {**LR, "init_scale": 0.1}),
    "clap_keep_lr1e-2": ("clap_paper", {**LR, "extra_loss": "normal_consistency", "extra_weight": 1.0}),
    "soft_keep_lr1e-2": ("soft_prompt", {**LR, "extra_loss": "normal_consistency", "extra_weight": 1.0}),
    "clap_gate_lr1e-2": ("clap_paper", {**LR, "apply_rule": "gate"}),
    "soft_gate_lr1e-2": ("soft_prompt", {**LR, "apply_rule": "gate"}),
    "clap_gate_keep_lr1e-2": ("clap_paper", {**LR, "apply_rule": "gate", "extra_loss": "normal_consistency",
                                             "extra_weight": 1.0}),
    "soft_gate_keep_lr1e-2": ("soft_prompt", {**LR, "apply_rule": "gate", "extra_loss": "normal_consistency",
                                              "extra_weight": 1.0}),
    "clap_norm_gate_lr1e-2": ("clap_paper", {**LR, "apply_rule": "gate", "normalise_h": True}),
    "clap_norm_gate_lr3e-2": ("clap_paper", {"lr": 3e-2, "apply_rule": "gate", "normalise_h": True}),
    "soft_gate_lr3e-2": ("soft_prompt", {"lr": 3e-2, "apply_rule": "gate"}),
    "clap_norm_gate_rows8_lr3e-2": ("clap_paper", {"lr": 3e-2, "apply_rule": "gate", "normalise_h": True,
                                                   "m": 8, "n": 8}),
    "soft_gate_rows8_lr3e-2": ("soft_prompt", {"lr": 3e-2, "apply_rule": "gate", "m": 8, "n": 8}),
    "clap_norm_gate_rows8_lr1e-1": ("clap_paper", {"lr": 1e-1, "apply_rule": "gate", "normalise_h": True,
                                                   "m": 8, "n": 8}),
    "soft_gate_rows8_lr1e-1": ("soft_prompt", {"lr": 1e-1, "apply_rule": "gate", "m": 8, "n": 8}),
    "clap_norm_gate_rows8_lr3e-2_long": ("clap_paper", {"lr": 3e-2, "apply_rule": "gate", "normalise_h": True,
                                                        "m": 8, "n": 8, "stage2_epochs": 300}),
    "soft_gate_rows8_lr3e-2_long": ("soft_prompt", {"lr": 3e-2, "apply_rule": "gate", "m": 8, "n": 8,
                                                    "stage2_epochs": 300}),
    "clap_gate_rows_lr1e-2": ("clap_paper", {**LR, "apply_rule": "gate", "stage1_readout": "prompt_rows"}),
    "soft_gate_rows_lr1e-2": ("soft_prompt", {**LR, "apply_rule": "gate", "stage1_readout": "prompt_rows"}),
    "clap_gate_visual_lr1e-2": ("clap_paper", {**LR, "apply_rule": "gate", "gate_feature": "visual"}),
    "soft_gate_visual_lr1e-2": ("soft_prompt", {**LR, "apply_rule": "gate", "gate_feature": "visual"}),
    "soft_deep_gate_lr1e-2": ("soft_prompt", {**LR, "apply_rule": "gate", "deep_prompt": True}),
    "clap_norm_deep_gate_lr1e-2": ("clap_paper", {**LR, "apply_rule": "gate", "normalise_h": True,
                                                  "deep_prompt": True}),
    "soft_deep_gate_lr1e-3": ("soft_prompt", {"apply_rule": "gate", "deep_prompt": True}),
    "clap_norm_deep_gate_lr1e-3": ("clap_paper", {"apply_rule": "gate", "normalise_h": True, "deep_prompt": True}),
    "soft_gate_b8_lr1e-2": ("soft_prompt", {**LR, "apply_rule": "gate", "batch_size": 8}),
    "clap_norm_gate_b8_lr1e-2": ("clap_paper", {**LR, "apply_rule": "gate", "normalise_h": True, "batch_size": 8}),
    "soft_gate_b8_lr3e-2": ("soft_prompt", {"lr": 3e-2, "apply_rule": "gate", "batch_size": 8}),
    "clap_norm_gate_b8_lr3e-2": ("clap_paper", {"lr": 3e-2, "apply_rule": "gate", "normalise_h": True,
                                                "batch_size": 8}),
    "soft_gate_lr1e-2_e600": ("soft_prompt", {**LR, "apply_rule": "gate", "stage2_epochs": 600}),
    "clap_norm_gate_lr1e-2_e600": ("clap_paper", {**LR, "apply_rule": "gate", "normalise_h": True,
                                                  "stage2_epochs": 600}),
    # rounds 9 and 10 varied the presets as they stood then (lr 1e-2, batch 8, normalised h for CLAP, gate), spelled
    # out here so that the commands in research/journal.md keep meaning what they ran as the presets move on
    **{f"{name}_t{t}": (recipe, {**changes, "gate_threshold": t}) for t in (0.7, 0.9)
       for name, (recipe, changes) in ROUND9.items()},
    **{f"{name}_scale{x}": (recipe, {**changes, "gate_threshold": 0.9, "init_scale": x}) for x in (0.1, 0.3)
       for name, (recipe, changes) in ROUND9.items()},
    # round 12: which of stage 2's feature terms holds P_B back (round 10's `clap` with one term switched off)
    **{f"clap_{tag}": ("clap_paper", {**ROUND10["clap"][1], **terms})
       for tag, terms in {"lreg0": {"lambda_reg": 0.0}, "ldir0": {"lambda_dir": 0.0},
                          "l0": {"lambda_reg": 0.0, "lambda_dir": 0.0}}.items()},
    # round 13: stage 2 on the frames the gate accepts, and a hinged L_dir (round 10's presets plus one change)
    "clap_r10": ROUND10["clap"],
    "soft_prompt_gated_r10": ROUND10["soft_prompt_gated"],
    **{f"{name}_{tag}": (ROUND10[name][0], {**ROUND10[name][1], **change})
       for name in ("clap", "soft_prompt_gated")
       for tag, change in {"gatefit": {"stage2_frames": "gate_accepted"}, "margin0.1": {"dir_margin": 0.1},
                           "margin0.3": {"dir_margin": 0.3},
                           "gatefit_margin0.1": {"stage2_frames": "gate_accepted", "dir_margin": 0.1}}.items()
       if name == "clap" or "margin" not in tag},
    # round 15: a lower bar for stage 2's frames than for deployment (round 14's presets plus stage2_threshold)
    "clap_r14": ROUND14["clap"],
    **{f"{name}_r20": spec for name, spec in ROUND20.items()},
    "soft_prompt_gated_r14": ROUND14["soft_prompt_gated"],
    **{f"{name}_s2t{t}": (recipe, {**changes, "stage2_threshold": t}) for t in (0.3, 0.5, 0.7)
       for name, (recipe, changes) in ROUND14.items()},
    # round 16: L_plan over every frame stage 2 trains on (the normal frames the gate accepts too), alone and with
    # a lower bar for those frames
    **{f"{name}_planall{tag}": (recipe, {**changes, "plan_frames": "all", **extra})
       for tag, extra in {"": {}, "_s2t0.5": {"stage2_threshold": 0.5}, "_s2t0.3": {"stage2_threshold": 0.3}}.items()
       for name, (recipe, changes) in ROUND14.items()},
    # and with no gate at all: the prompts on every frame of the roadblock, trained on every frame's trajectory
    **{f"{name.removesuffix('_prompt_gated')}_ungated_planall": (recipe, {**{k: v for k, v in changes.items()
                                               if k not in ("apply_rule", "gate_threshold", "stage2_frames")},
                                            "plan_frames": "all"})
       for name, (recipe, changes) in ROUND14.items()},
    # round 17: stage 2 on the hard frames the gate accepts and on every normal frame (in-sample the gate accepts
    # almost no normal frame), with L_plan on the challenging frames (the paper) or on all of stage 2's frames
    **{f"{name}_s2hard{tag}": (recipe, {**changes, "stage2_frames": "gate_accepted_hard", **extra})
       for tag, extra in {"": {}, "_planall": {"plan_frames": "all"}}.items()
       for name, (recipe, changes) in ROUND14.items()},
    "clap_s2hard_planall_lreg0": ("clap_paper", {**ROUND14["clap"][1], "stage2_frames": "gate_accepted_hard",
                                                 "plan_frames": "all", "lambda_reg": 0.0}),
    # and on every training frame (the gate decides at deployment only), L_plan on all of them
    **{f"{name}_s2all_planall": (recipe, {**changes, "stage2_frames": "all", "plan_frames": "all"})
       for name, (recipe, changes) in ROUND14.items()},
    # round 19: stage 1 also keeps the trajectories with P_A alone close to the frozen planner's
    **{f"clap_keep{w}": ("clap_paper", {**ROUND14["clap"][1], "stage1_keep": w}) for w in (0.3, 1.0, 3.0)},
    # round 20: P_A trained on in stage 2 with P_B, as one prompt of m + n rows that starts as [P_A, fresh P_B]
    "clap_trainA": ("clap_paper", {**ROUND14["clap"][1], "stage2_p_a": "trained"}),
    "clap_no_stage1_trainA": ("clap_paper_no_stage1", {**ROUND14["clap"][1], "stage2_p_a": "trained"}),
    # round 21: the trained prompt conditioned on the frame, plus a per-frame mixture of K basis prompts weighted by
    # the frame's visual-row mean, or (s1) by h(P_A) as stage 1 reads it
    **{f"{name}_mix{k}{tag}": (ROUND20[name][0], {**ROUND20[name][1], "prompt_mixture": k,
                                                 "mixture_feature": feature})
       for k in (2, 4, 8) for tag, feature in (("", "visual"), ("s1", "stage1"))
       for name in ("clap", "soft_prompt_gated", "clap_no_stage1", "clap_random_dir")},
    # ... and without the gate: the prompts on every frame, L_plan on every training frame (hard and normal), so the
    # mixture itself has to learn to leave normal frames alone
    **{f"{name.removesuffix('_gated')}_open{suffix}": (ROUND20[name][0], {
        **{k: v for k, v in ROUND20[name][1].items() if k not in ("apply_rule", "gate_threshold", "stage2_frames")},
        "plan_frames": "all", **mix})
       for suffix, mix in (("", {}), ("_mix4", {"prompt_mixture": 4}), ("_mix8", {"prompt_mixture": 8}),
                           ("_mix4s1", {"prompt_mixture": 4, "mixture_feature": "stage1"}))
       for name in ("clap", "soft_prompt_gated", "clap_no_stage1", "clap_random_dir")},
    # round 22: what the mixture reads (the frozen planner's readout, which has also read the ego status and history;
    # both; the visual rows at the last block), and an L2 penalty on its weights, for the current presets
    **{f"{name}_{tag}": (METHODS[name].recipe, {**dict(METHODS[name].changes), **extra})
       for tag, extra in {"readout": {"mixture_feature": "readout"},
                          "vreadout": {"mixture_feature": "visual_readout"},
                          "cams": {"mixture_feature": "cameras"}, "cols": {"mixture_feature": "camera_columns"},
                          "mixblock2": {"mixture_layer": 2}, "readout2": {"mixture_feature": "readout", "mixture_layer": 2},
                          **{f"mixl2{x}": {"mixture_l2": x} for x in (1e-3, 1e-2, 1e-1)},
                          # the frozen planner's trajectory kept on the normal frames, beside L_plan on them
                          **{f"keepn{x}": {"extra_loss": "normal_consistency", "extra_weight": x} for x in (0.3, 1.0)},
                          "cols_keepn1.0": {"mixture_feature": "camera_columns", "extra_loss": "normal_consistency",
                                            "extra_weight": 1.0},
                          "cols_mixl20.01": {"mixture_feature": "camera_columns", "mixture_l2": 1e-2}}.items()
       for name in ("clap", "soft_prompt_mixture", "clap_no_stage1", "clap_random_dir")},
    # issue 15: the low-rank adapter (`lora`: rank 4, lr 1e-3) at other ranks and learning rates
    **{f"lora_r{r}_lr{lr:g}": ("low_rank_adapter", {**dict(METHODS["lora"].changes), "lr": lr,
                                                    "adapter": AdapterSettings(rank=r)})
       for r in (2, 4, 16) for lr in (1e-3, 3e-3, 1e-2)},
    # issue 15: the adapter keeping the frozen trajectory on its normal training frames
    **{f"lora_keepn{w:g}": ("low_rank_adapter", {**dict(METHODS["lora"].changes), "extra_loss": "normal_consistency",
                                                 "extra_weight": w}) for w in (0.3, 1.0, 3.0)},
    # issue 15: the adapter behind the gate at lower thresholds than lora_gated's p > 0.9 (now a product method)
    **{f"lora_gated_t{t:g}": ("low_rank_adapter", {**dict(METHODS["lora_gated"].changes),
                                                   "gate": GateSettings(threshold=t)})
       for t in (0.5, 0.7)},
    # ... and trained for half the epochs (25 + 50)
    "lora_e75": ("low_rank_adapter", {**dict(METHODS["lora"].changes), "stage1_epochs": 25, "stage2_epochs": 50}),
    # issue 15: prompt lengths between 16 and 100 rows for clap and the soft prompt with the same conditioning
    **{f"{name}_rows{2 * r}": (METHODS[name].recipe, {**dict(METHODS[name].changes), "m": r, "n": r})
       for r in (8, 25) for name in ("clap", "soft_prompt_mixture")},
    # a stronger L2 penalty on the gate (standardised features; 1e-2 until now)
    **{f"{name}_gl2{x}": (recipe, {**changes, "gate_l2": x}) for x in (0.1, 1.0)
       for name, (recipe, changes) in ROUND14.items()},
    # issue 28's screen of development worlds: the shipped methods at a third of their epochs (15 + 35)
    **{f"{name}_short": (METHODS[name].recipe, {**dict(METHODS[name].changes), "stage1_epochs": 15,
                                                "stage2_epochs": 35})
       for name in ("clap", "soft_prompt_mixture")},
    # issue 28, rounds on the development worlds: L_plan toward a fine-tuned teacher's trajectories (distillation),
    # toward the mean of the teacher's and the expert's; and more optimisation (3x stage 2's epochs, a higher lr)
    **{f"{name}_{tag}": (METHODS[name].recipe, {**dict(METHODS[name].changes), **extra})
       for tag, extra in {"teacher": {"plan_target": "teacher"}, "teachermean": {"plan_target": "mean"},
                          "s2x3": {"stage2_epochs": 300}, "lr3e-2": {"lr": 3e-2},
                          "ego": {"mixture_feature": "camera_columns_ego"},
                          "mix8ego": {"mixture_feature": "camera_columns_ego", "mixture": MixtureSettings(k=8)}}.items()
       for name in ("clap", "soft_prompt_mixture")},
}


def variant_settings(name: str, seed: int = 0):
    """The research settings of variant ``name`` at ``seed``."""
    import dataclasses

    from research.engine import from_flat

    return dataclasses.replace(from_flat(VARIANTS[name][1]), seed=seed)


def _run(args):
    import torch

    torch.set_num_threads(1)
    from clap.catalog import Catalog
    from clap.jobs.run import PromptJob, run_recipe
    from clap.planner.backbone import require
    from clap.planner.loading import capabilities
    from research.engine import ResearchSettings, train_variant

    catalog_root, planner, rb, name, seed, pv, vv, roadblocks = args
    recipe = None if name == "frozen" else VARIANTS[name][0]
    settings = ResearchSettings(seed=seed) if recipe is None else variant_settings(name, seed)
    require(name, settings.needs, planner.kind, capabilities(planner.kind), planner.backbone_hash)
    t0 = time.perf_counter()
    result = run_recipe(Catalog(catalog_root), planner, PromptJob(rb, name, seed, "validation"), settings, recipe,
                        pv, vv, roadblocks, {}, train_variant)
    return result, time.perf_counter() - t0


def run_variants(workdir: Path, planner, names: list[str], seeds: list[int], workers: int = 2):
    """Train every variant on the train role of every roadblock and score it on the validation traversal.
    Returns (outputs keyed by (variant, roadblock, seed) -> (JobResult, seconds), roadblocks, wall seconds)."""
    import multiprocessing

    from clap.catalog import Catalog
    from clap.partition.frames import read_partition, roadblocks_of
    from clap.partition.oracle import write_oracle_partition, write_validation_split

    catalog_root = str(workdir / "catalog")
    catalog = Catalog(catalog_root)
    pv = write_oracle_partition(catalog, workdir / "world" / "oracle" / "labels.parquet", "research")
    vv = write_validation_split(catalog, pv, "research")
    roadblocks = roadblocks_of(read_partition(catalog, pv))
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; --list shows them")
    for name in names:
        variant_settings(name)  # a variant whose overrides do not make settings fails here, before any job
    work = [(catalog_root, planner, rb, "frozen", 0, pv, vv, roadblocks) for rb in roadblocks]
    work += [(catalog_root, planner, rb, name, s, pv, vv, roadblocks) for name in names for rb in roadblocks
             for s in seeds]
    keys = [("frozen", rb, 0) for rb in roadblocks] + [(n, rb, s) for n in names for rb in roadblocks for s in seeds]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        outputs = dict(zip(keys, pool.map(_run, work)))
    return outputs, roadblocks, time.perf_counter() - t0


def totals(outputs, roadblocks, name: str, seed: int, subset: str) -> tuple[float, int]:
    """Frame-weighted ADE of one variant and seed over every roadblock's ``subset`` frames, and their count."""
    rows = [r for rb in roadblocks for r in outputs[(name, rb, seed)][0].rows if r.subset == subset]
    n = sum(r.n_frames for r in rows)
    return (sum(r.ade * r.n_frames for r in rows) / n if n else float("nan")), n


def print_table(outputs, roadblocks, names: list[str], seeds: list[int], planner, wall: float, workers: int) -> None:
    import numpy as np

    f_hard, n_hard = totals(outputs, roadblocks, "frozen", 0, "hard")
    f_norm, n_norm = totals(outputs, roadblocks, "frozen", 0, "normal")
    print(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; planner "
          f"{planner.backbone_hash}; validation split: {n_hard} hard + {n_norm} normal frames of {len(roadblocks)} "
          f"roadblocks; seeds {seeds}; {len(outputs)} jobs in {wall:.0f} s ({workers} workers)")
    # the roadblock holding the largest share of the frozen planner's normal-frame error can carry the normal column
    # alone (research/journal.md, round 21), so the table also gives the normal frames of every other roadblock
    heavy = max(roadblocks, key=lambda rb: sum(r.ade * r.n_frames for r in outputs[("frozen", rb, 0)][0].rows
                                               if r.subset == "normal"))
    rest = [rb for rb in roadblocks if rb != heavy]
    f_rest, _ = totals(outputs, rest, "frozen", 0, "normal")
    print(f"frozen: hard {f_hard:.3f}, normal {f_norm:.3f}, normal without {heavy} {f_rest:.3f}\n")
    print(f"| variant | hard ADE | normal ADE | hard vs frozen | normal vs frozen | normal without {heavy} vs frozen "
          "| gate: hard on / normal on | s per job |")
    print("|---|---|---|---|---|---|---|---|")
    for name in names:
        hard = [totals(outputs, roadblocks, name, s, "hard")[0] for s in seeds]
        norm = [totals(outputs, roadblocks, name, s, "normal")[0] for s in seeds]
        on_h = [totals(outputs, roadblocks, name, s, "hard_gated_on")[1] for s in seeds]
        on_n = [totals(outputs, roadblocks, name, s, "normal_gated_on")[1] for s in seeds]
        gate = "-"
        if variant_settings(name).gate is not None:
            gate = f"{np.mean(on_h) / n_hard:.0%} / {np.mean(on_n) / n_norm:.0%}"
        secs = np.mean([outputs[(name, rb, s)][1] for rb in roadblocks for s in seeds])
        norm_rest = np.mean([totals(outputs, rest, name, s, "normal")[0] for s in seeds])
        print(f"| {name} | {np.mean(hard):.3f} | {np.mean(norm):.3f} | {np.mean(hard) / f_hard:.2f}x | "
              f"{np.mean(norm) / f_norm:.2f}x | {norm_rest / f_rest:.2f}x | {gate} | {secs:.0f} |", flush=True)
    print("\nper roadblock (hard / normal vs frozen, seed mean):")
    for rb in roadblocks:
        fh = next((r.ade for r in outputs[("frozen", rb, 0)][0].rows if r.subset == "hard"), float("nan"))
        fn = next((r.ade for r in outputs[("frozen", rb, 0)][0].rows if r.subset == "normal"), float("nan"))
        cells = []
        for name in names:
            h = np.mean([next((r.ade for r in outputs[(name, rb, s)][0].rows if r.subset == "hard"), np.nan)
                         for s in seeds])
            n = np.mean([next((r.ade for r in outputs[(name, rb, s)][0].rows if r.subset == "normal"), np.nan)
                         for s in seeds])
            cells.append(f"{name} {h / fh:.2f}/{n / fn:.2f}")
        print(f"  {rb} (frozen {fh:.2f}/{fn:.2f}): " + ", ".join(cells))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path)
    parser.add_argument("--variants", default="clap_paper,soft_prompt")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--planner", default=None, help="backbone hash (prefix); the newest planner without it")
    parser.add_argument("--list", action="store_true")
    args = parser.parse_args()
    if args.list:
        for name, (recipe, overrides) in VARIANTS.items():
            print(f"{name}: {recipe} {overrides}")
        return

    from clap.catalog import Catalog
    from clap.planner.artifacts import latest_planner

    planner = latest_planner(Catalog(str(args.workdir / "catalog")), args.planner)
    names = [v for v in args.variants.split(",") if v]
    seeds = [int(s) for s in args.seeds.split(",")]
    outputs, roadblocks, wall = run_variants(args.workdir, planner, names, seeds, args.workers)
    print_table(outputs, roadblocks, names, seeds, planner, wall, args.workers)


if __name__ == "__main__":
    main()
