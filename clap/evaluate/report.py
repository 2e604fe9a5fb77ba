"""The evaluation report: the paper's tables from the evaluation table, and its figures, as Markdown + PNG."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow.dataset as pads
import torch

from clap.catalog import Catalog, FileRef
from clap.evaluate import figures
from clap.evaluate.predict import predict_frames
from clap.evaluate.summary import (condition_means, coverage_warnings, gate_rates, method_means, per_roadblock,
                                   read_evaluation, relative)
from clap.methods.registry import ablation_groups, augmentation_pairs, method_order, scope_pairs, shown_method
from clap.partition.frames import MERGED, load_frames
from clap.planner.artifacts import latest_planner
from clap.planner.loading import load_backbone
from clap.prompting.features import stage1_view
from clap.prompting.prompt_set import load_prompts


@dataclass(frozen=True, slots=True)
class EvaluationReport:
    markdown: Path
    figures: tuple[Path, ...]
    means: dict[str, dict[str, float]]


def _fmt(x: float | None) -> str:
    return "-" if x is None or pd.isna(x) or not np.isfinite(x) else f"{x:.3f}"


def _table1(means: dict) -> list[str]:
    ref = means.get("frozen")
    lines = ["| method | Hard ADE@4s | vs frozen | Normal ADE@4s | vs frozen | Overall ADE@4s | vs frozen | seeds |",
             "|---|---|---|---|---|---|---|---|"]
    for m, v in means.items():
        cells = []
        for k in ("hard", "normal", "overall"):
            spread = f" ± {v[f'{k}_std']:.3f}" if v["n_seeds"] > 1 else ""
            cells += [f"{_fmt(v[k])}{spread}", relative(v[k], ref[k]) if ref else "-"]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {v['n_seeds']} |")
    return lines


def _safety_table(means: dict) -> list[str]:
    """Safety beside ADE: the plans against the annotated scene and the map (clap.evaluate.safety)."""
    if not any(v.get("n_scored") for v in means.values()):
        return ["## Safety", "", "No frame was scored: the catalog has no annotations (logs without `anns`, or "
                "ingested before clap read them).", ""]
    def pct(x):
        return "-" if x is None or not np.isfinite(x) else f"{x:.1%}"
    lines = ["## Safety beside ADE", "",
             "The plans of the hard and normal frames against the annotated boxes at their logged future poses and "
             "the drivable-area map, scored as NAVSIM's PDM score is (docs/evaluation.md says where it differs): "
             "collisions are at-fault ones; NC, DAC, EP, TTC and comfort are means of the sub-scores; PDM is "
             "NC x DAC x (5 EP + 5 TTC + 2 comfort) / 12. Mean over seeds.", "",
             "| method | frames scored | collisions | on hard frames | NC | DAC | EP | TTC | comfort | PDM |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for m, v in means.items():
        lines.append(f"| {m} | {v['n_scored']:,} | {pct(v['collision_rate'])} | {pct(v['hard_collision_rate'])} | "
                     + " | ".join(_fmt(v[k]) for k in ("nc", "dac", "ep", "ttc", "comfort", "pdm")) + " |")
    return lines + [""]


def _table3(df: pd.DataFrame) -> list[str]:
    """Table 3 (the paper's augmentation experiment): hard and normal ADE matched and shifted, for frozen, the
    augmented methods and their twins; empty when the run evaluated no shifted view."""
    if set(df.view) == {"clear"}:
        return []
    pairs = [p for p in augmentation_pairs() if p[0] in set(df.method)]
    methods = [m for m in method_order(["frozen", *[x for p in pairs for x in (p[1], p[0])]]) if m in set(df.method)]
    cols = condition_means(df[df.method.isin(methods)])
    kinds = [k for k in ("matched", "shifted, edited", "shifted, world") if k in cols]
    head = " | ".join(f"{sub} {k}" for sub in ("hard", "normal") for k in kinds)
    lines = ["## Table 3: matched and shifted conditions", "",
             "ADE@4s on the test frames as recorded (matched) and in rain and at dusk (shifted, pooled over the two "
             "conditions): as an editor made them (`edited`, the paper's protocol; frames whose edit the gate "
             "rejected are left out) and as the world renders them itself (`world`, weather no editor made). "
             "`*_aug` methods trained on the original plus the edited trainval frames.", "",
             f"| method | {head} | seeds |", "|---|" + "---|" * (2 * len(kinds) + 1)]
    frozen = {k: cols[k].get("frozen") for k in kinds}
    for m in methods:
        cells = []
        for sub in ("hard", "normal"):
            for k in kinds:
                v = cols[k].get(m)
                ref = frozen[k]
                rel = f" ({relative(v[sub], ref[sub])})" if v is not None and ref is not None and m != "frozen" else ""
                cells.append("-" if v is None else f"{_fmt(v[sub])}{rel}")
        seeds = max((cols[k][m]["n_seeds"] for k in kinds if m in cols[k]), default=0)
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {seeds} |")
    if "frozen" in cols.get("matched", {}):
        base = cols["matched"]["frozen"]
        drops = [f"{k} {relative(cols[k]['frozen']['hard'], base['hard'])} hard, "
                 f"{relative(cols[k]['frozen']['normal'], base['normal'])} normal"
                 for k in kinds[1:] if "frozen" in cols[k]]
        if drops:
            lines += ["", f"The frozen planner under the shift, against matched: {'; '.join(drops)}."]
    per_view = [v for v in cols if "/" in v]
    if per_view:
        lines += ["", "| method | " + " | ".join(f"hard {v}" for v in per_view) + " |",
                  "|---|" + "---|" * len(per_view)]
        for m in methods:
            lines.append(f"| {m} | " + " | ".join(_fmt(cols[v][m]["hard"]) if m in cols[v] else "-"
                                                  for v in per_view) + " |")
    return [*lines, ""]


def _augmentation_section(catalog: Catalog, out: Path, figs: list) -> list[str]:
    """The edits themselves: cameras before and after, and what the geometry gate refused (nothing without edits)."""
    if catalog.version("augmented_frames") is None:
        return []
    from clap.augment.store import current_rows
    from clap.evaluate.augment_figures import edit_grid, rejected_edits

    rows = current_rows(catalog)
    counts = rows.groupby(["editor", "split", "condition", "status"]).size().unstack("status", fill_value=0)
    lines = ["## Augmentation", "", "| editor | split | condition | kept | rejected |", "|---|---|---|---|---|"]
    for (editor, split, cond), r in counts.iterrows():
        lines.append(f"| {editor} | {split} | {cond} | {int(r.get('kept', 0)):,} | {int(r.get('rejected', 0)):,} |")
    grid = edit_grid(catalog, out)
    if grid is not None:
        figs.append(grid)
        lines += ["", "Recorded cameras (CAM_F0, L0, R0, B0), then their kept rain and dusk edits, one test frame "
                  "per roadblock:", "", f"![edits]({grid.name})"]
    table, fig = rejected_edits(catalog, out)
    if len(table):
        lines += ["", f"{len(table):,} edits failed the geometry gate on every attempt and are kept out of every "
                  "training and evaluation set; the first of them (worst camera's scores):", "",
                  "| frame | split | roadblock | condition | attempts | corner shift (px) | min tile edge recall | why |",
                  "|---|---|---|---|---|---|---|---|",
                  *[f"| {r.token} | {r.split} | {r.roadblock_id} | {r.condition} | {r.attempt + 1} | "
                    f"{_fmt(r.corner_shift_px)} | {_fmt(r.min_tile_edge_recall)} | {r.gate_reason[:120]} |"
                    for r in table.head(12).itertuples()]]
        if fig is not None:
            figs.append(fig)
            lines += ["", f"![rejected]({fig.name})"]
    return [*lines, ""]


def _subset_means(df: pd.DataFrame, subset: str) -> dict[str, float]:
    out = {}
    for (method, seed), g in df[df.subset == subset].groupby(["method", "seed"]):
        out.setdefault(method, []).append(float((g.ade * g.n_frames).sum() / g.n_frames.sum()))
    return {m: float(np.mean(v)) for m, v in out.items()}


def _phase_table(df: pd.DataFrame, methods: list[str]) -> list[str]:
    before, after = _subset_means(df, "normal_before"), _subset_means(df, "normal_after")
    lines = ["| method | normal before the event | vs frozen | normal after the event | vs frozen |",
             "|---|---|---|---|---|"]
    for m in methods:
        b, a = before.get(m, np.nan), after.get(m, np.nan)
        lines.append(f"| {m} | {_fmt(b)} | {relative(b, before.get('frozen', np.nan))} | {_fmt(a)} | "
                     f"{relative(a, after.get('frozen', np.nan))} |")
    return lines


def _roadblock_table(table: pd.DataFrame) -> list[str]:
    cols = list(table.columns)
    lines = ["| roadblock | method | " + " | ".join(cols) + " | hard vs frozen |", "|---" * (len(cols) + 3) + "|"]
    for (rb, m), row in table.iterrows():
        frozen = table.loc[(rb, "frozen"), "hard"] if (rb, "frozen") in table.index else np.nan
        lines.append(f"| {rb} | {m} | " + " | ".join(_fmt(row[c]) for c in cols) + f" | {relative(row['hard'], frozen)} |")
    return lines


def _prompt_refs(catalog: Catalog, method: str, protocol: str, labels: str) -> tuple[dict[str, FileRef], int]:
    """Scope -> prompt file of ``method``'s lowest seed under ``protocol``, and the readout layer it was trained at."""
    if catalog.version("prompts") is None:
        return {}, 0
    rows = catalog.read_table("prompts").to_pandas()
    rows = rows[(rows.method == method) & (rows.protocol == protocol) & (rows.partition_source == labels)]
    if rows.empty:
        return {}, 0
    rows = rows[rows.seed == rows.seed.min()]
    refs = {r.roadblock_id: FileRef("prompt_weights", r.path, Path(r.path).stem, 0) for r in rows.itertuples()}
    return refs, int(rows.layer.iloc[0])


def _front_images(catalog: Catalog, split: str, tokens: list[str]) -> dict[str, np.ndarray]:
    frames = catalog.read_table("frames", filter=pads.field("split") == split).to_pandas().set_index("token")
    out = {}
    for t in tokens:
        img = cv2.imread(str(Path(frames.at[t, "sensor_root"]) / frames.at[t, "cam_f0"]), cv2.IMREAD_COLOR)
        if img is not None:
            out[t] = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return out


def _figures_from_model(catalog: Catalog, df: pd.DataFrame, split: str, method: str, out: Path,
                        model_dir: str | None = None) -> list[Path]:
    """Trajectories and embeddings need the planner, the held-out frames and ``method``'s prompts."""
    ref = latest_planner(catalog, df.backbone_hash.iloc[0])
    if model_dir is not None:  # the VLM read from another folder (the load checks it holds the same weights)
        ref = dataclasses.replace(ref, model_dir=model_dir)
    model = load_backbone(catalog, ref)
    protocol = "test" if split == "test" else "validation"
    roadblocks = sorted(df.roadblock_id.unique())
    held = load_frames(catalog, model.cameras, int(df.partition_version.iloc[0]), roadblocks, "eval", protocol,
                       source=str(df.eval_partition_source.iloc[0]))
    refs, layer = _prompt_refs(catalog, method, protocol, str(df.partition_source.iloc[0]))
    frozen = predict_frames(model, held.data, None, layer)
    paths = [figures.embedding_by_roadblock(frozen.readout, held.data.roadblock_ids, out / "embedding_roadblocks.png",
                                            f"frozen planner: readout h at layer {layer} of {split} frames, PCA")]
    panels, views = [], {"frozen h": [], f"h(P_A) of {method}": [], f"prompt mixture of {method}": []}
    for rb in roadblocks:
        idx = held.where(rb)
        set_ref = refs.get(rb, refs.get(MERGED))
        hard = held.challenging[idx]
        views["frozen h"].append((rb, frozen.readout[idx], hard))
        if set_ref is None:
            continue
        pset = load_prompts(catalog, set_ref, method)
        sub = held.data.subset(idx)
        with torch.no_grad():
            emb = model.embed(model.inputs(sub, np.arange(len(sub))))
            cache = model.cache_prefix(emb)  # one prefix pass for both views below
            # stage 1's view: P_A with P_B left out, positions kept; when stage 2 trained P_A on, the set keeps
            # stage 1's own P_A beside its prompt (or, in files written before it did, its gate holds it)
            stage1_p_a = None
            if len(pset.prompts) == 2:
                stage1_p_a, reserved = pset.prompts[0], pset.prompts[1].shape[1]
            elif pset.stage1_p_a is not None:
                stage1_p_a = pset.stage1_p_a
                reserved = pset.prompts[0].shape[1] - stage1_p_a.shape[1]
            elif pset.d_star is not None and pset.gate is not None and pset.gate.prompt is not None:
                stage1_p_a, reserved = pset.gate.prompt, pset.gate.n_reserved
            if stage1_p_a is not None:
                h_a = stage1_view(model, emb, stage1_p_a, reserved, layer, cache=cache).float().cpu().numpy()
                views[f"h(P_A) of {method}"].append((rb, h_a, hard))
            if pset.mixture is not None:  # each frame's weights on the basis prompts: the prompt it was given
                coeff = pset.mixture.coefficients(pset.mixture.features(model, emb, cache)).float().cpu().numpy()
                views[f"prompt mixture of {method}"].append((rb, coeff, hard))
        if hard.any():
            with_prompts = predict_frames(model, sub, pset, layer)
            hard_idx = np.flatnonzero(hard)
            # the challenging frame of median frozen error: typical, not the best case
            order = hard_idx[np.argsort(frozen.ade[idx][hard_idx])]
            k = order[len(order) // 2]
            panels.append({"token": sub.tokens[k], "gt": sub.future[k].numpy(), "frozen": frozen.trajectory[idx][k],
                           "clap": with_prompts.trajectory[k],
                           "title": f"{rb}: ADE frozen {frozen.ade[idx][k]:.2f} m, {method} {with_prompts.ade[k]:.2f} m"})
    if panels:
        images = _front_images(catalog, split if split == "test" else "trainval", [p["token"] for p in panels])
        for p in panels:
            p["image"] = images.get(p["token"], np.zeros((72, 128, 3), np.uint8))
        paths.append(figures.trajectories(panels, out / "trajectories.png", method))
    views = {k: v for k, v in views.items() if len(v) == len(roadblocks)}
    paths.append(figures.embedding_by_label(views, out / "embedding_challenging.png"))
    return paths


def write_evaluation_report(catalog: Catalog, out: str | Path, split: str = "test", backbone_hash: str | None = None,
                            figure_method: str | None = None, model_dir: str | None = None, labels: str = "oracle",
                            eval_labels: str | None = None) -> EvaluationReport:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    df = read_evaluation(catalog, split, backbone_hash, labels, eval_labels)
    means = method_means(df)
    methods = list(means)
    table = per_roadblock(df)
    table = table.reindex(pd.MultiIndex.from_tuples(
        sorted(table.index, key=lambda i: (i[0], method_order(methods).index(i[1]) if i[1] in methods else 99))))
    figs = [figures.method_bars(means, out / "methods.png"), figures.roadblock_ratios(table, out / "roadblocks.png")]
    figure_method = shown_method(methods, figure_method)
    if figure_method is not None:
        figs += _figures_from_model(catalog, df, split, figure_method, out, model_dir)
    md = [f"# CLAP evaluation on the {split} frames", "",
          f"Catalog `{catalog.root}`, planner `{df.backbone_hash.iloc[0]}`, partition v{int(df.partition_version.iloc[0])} "
          f"(prompts trained on source `{df.partition_source.iloc[0]}`, held-out labels from "
          f"`{df.eval_partition_source.iloc[0]}`), "
          f"{df.roadblock_id.nunique()} roadblocks; written {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC. "
          "ADE@4s in metres, frame-weighted over roadblocks, mean over seeds (± the standard deviation over seeds).", "",
          "## Table 1: every method", "", *_table1(means), "",
          *[f"- **Not comparable:** {line}." for line in coverage_warnings(df)], "", "![methods](methods.png)", "",
          *_safety_table(means)]
    frozen = {"frozen": means["frozen"]} if "frozen" in means else {}
    for base, names in ablation_groups().items():
        ablation = {m: means[m] for m in names if m in means}
        if len(ablation) > 1:
            md += [f"## Table 2: ablation of the two stages of `{base}`", "",
                   f"`{names[1]}`: no stage 1 (P_A random; frozen in stage 2 unless the method trains it on), "
                   "stage 2 on L_plan + λ2 L_reg; "
                   f"`{names[2]}`: d* replaced by random orthonormal directions.", "",
                   *_table1({**frozen, **ablation}), ""]
    for merged, per_rb in scope_pairs():
        if merged in means and per_rb in means:
            md += [f"## Merged scope vs per-roadblock prompts (`{per_rb}`)", "",
                   f"`{merged}`: the {per_rb} recipe trained once on every roadblock's frames and applied everywhere.",
                   "", *_table1({**frozen, merged: means[merged], per_rb: means[per_rb]}), ""]
    rates = gate_rates(df)
    if rates:
        md += ["## The per-frame rule on the evaluation labels", "",
               "Share of the split's hard and normal frames the rule gave the prompts (mean over seeds); the rule "
               "reads only the frame's inputs and the roadblock's stored P_A, never a label.", "",
               "| method | hard frames on | normal frames on | balanced accuracy |", "|---|---|---|---|",
               *[f"| {m} | {r['hard_on']:.1%} | {r['normal_on']:.1%} | {r['balanced_accuracy']:.3f} |"
                 for m, r in rates.items()], ""]
    md += _table3(read_evaluation(catalog, split, df.backbone_hash.iloc[0], labels, eval_labels, view=None))
    md += _augmentation_section(catalog, out, figs)
    md += ["## Normal frames before and after the event", "", *_phase_table(df, methods), "",
           "## Per roadblock", "", "![per roadblock](roadblocks.png)", "", *_roadblock_table(table), ""]
    names = {p.name for p in figs}
    if "trajectories.png" in names:
        md += ["## Trajectories on challenging frames", "",
               f"One challenging {split} frame per roadblock (the one of median frozen error): ground truth green, "
               f"frozen red, {figure_method} blue.", "", "![trajectories](trajectories.png)", ""]
    if "embedding_roadblocks.png" in names:
        md += ["## Hidden states", "", "![by roadblock](embedding_roadblocks.png)", "",
               f"Per roadblock, challenging vs normal {split} frames by PCA: the frozen readout, and where "
               f"`{figure_method}` has them, h(P_A) as its stage 1 reads it and each frame's weights on the basis "
               "prompts of its frame-conditioned prompt.", "",
               "![challenging vs normal](embedding_challenging.png)", ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    (out / "summary.json").write_text(json.dumps({"methods": means, "gates": rates}, indent=2, sort_keys=True))
    return EvaluationReport(path, tuple(figs), means)
