"""Summaries of the evaluation table: frame-weighted means per method and seed, then the mean over seeds."""

from __future__ import annotations

import numpy as np
import pandas as pd

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.methods.registry import method_order


def read_evaluation(catalog: Catalog, split: str = "test", backbone_hash: str | None = None,
                    labels: str = "oracle", eval_labels: str | None = None,
                    view: str | None = "clear") -> pd.DataFrame:
    """The evaluation rows of ``split`` for one planner (default: the planner of the frozen rows, which every
    run writes; the last one the table scan returns when several planners were evaluated), of prompts trained on
    partition source ``labels`` and evaluated on ``eval_labels``' held-out labels (default the same), seen in
    ``view`` (clear, or a shifted view of Table 3; None: every view's rows)."""
    if catalog.version("evaluation") is None:
        raise ClapError(f"no evaluation table in the catalog at {catalog.root}; run `clap prompts train` "
                        "(or `clap demo`) first")
    df = catalog.read_table("evaluation").to_pandas()
    df = df[df.split == split]
    if df.empty:
        raise ClapError(f"the evaluation table at {catalog.root} has no rows for split {split!r}")
    eval_labels = eval_labels or labels
    sourced = df[(df.partition_source == labels) & (df.eval_partition_source == eval_labels)]
    if sourced.empty:
        have = sorted({f"{a} (held-out labels {b})" for a, b in zip(df.partition_source, df.eval_partition_source)})
        raise ClapError(f"no evaluation rows of prompts trained on partition {labels!r} with held-out labels "
                        f"{eval_labels!r} in split {split!r}; the table has: {', '.join(have)}")
    df = sourced
    if view is not None:
        df = df[df.view == view]
        if df.empty:
            raise ClapError(f"no evaluation rows seen in view {view!r} in split {split!r}; the table has views "
                            f"{', '.join(sorted(set(sourced.view)))}")
    if backbone_hash is None:
        frozen = df[df.method == "frozen"]
        backbone_hash = (frozen if not frozen.empty else df).backbone_hash.iloc[-1]
    df = df[df.backbone_hash.str.startswith(backbone_hash)]
    if df.empty:
        raise ClapError(f"no evaluation rows for planner {backbone_hash!r} in split {split!r}")
    return df.reset_index(drop=True)


def _weighted(g: pd.DataFrame) -> tuple[float, int]:
    n = g.n_frames.sum()
    return (float((g.ade * g.n_frames).sum() / n) if n else float("nan")), int(n)


SAFETY = ("collision_rate", "nc", "dac", "ep", "ttc", "comfort", "pdm")


def _safety(g: pd.DataFrame) -> dict[str, float]:
    """Each safety column's mean over the scored frames of ``g``'s rows (weighted by n_scored; NaN where none)."""
    out = {}
    if "n_scored" not in g:  # rows built without safety columns (an older frame of rows)
        return {col: float("nan") for col in SAFETY}
    for col in SAFETY:
        have = g[g[col].notna() & (g.n_scored > 0)]
        n = have.n_scored.sum()
        out[col] = float((have[col] * have.n_scored).sum() / n) if n else float("nan")
    return out


def per_seed(df: pd.DataFrame) -> pd.DataFrame:
    """One row per method and seed: hard, normal and overall ADE over every roadblock's frames; the safety
    sub-scores over the hard and normal frames together (``collision_rate``, ``pdm``, ...) and the share of hard
    frames with a collision (``hard_collision_rate``); ``n_scored``: the frames they are over."""
    rows = []
    for (method, seed), g in df.groupby(["method", "seed"], sort=False):
        hard, n_hard = _weighted(g[g.subset == "hard"])
        normal, n_normal = _weighted(g[g.subset == "normal"])
        overall = (hard * n_hard + normal * n_normal) / max(n_hard + n_normal, 1)
        both = g[g.subset.isin(["hard", "normal"])]
        rows.append({"method": method, "seed": seed, "hard": hard, "normal": normal, "overall": overall,
                     "n_hard": n_hard, "n_normal": n_normal, **_safety(both),
                     "hard_collision_rate": _safety(g[g.subset == "hard"])["collision_rate"],
                     "n_scored": int(both.n_scored.sum()) if "n_scored" in both else 0})
    return pd.DataFrame(rows)


def method_means(df: pd.DataFrame) -> dict[str, dict[str, float]]:
    """{method: {hard, normal, overall, *_std over seeds, the safety sub-scores (per_seed), n_seeds, n_scored,
    n_roadblocks}} in the report's order."""
    seeds = per_seed(df)
    out = {}
    for method in method_order(seeds.method.unique()):
        g = seeds[seeds.method == method]
        entry = {k: float(g[k].mean()) for k in ("hard", "normal", "overall", *SAFETY, "hard_collision_rate")}
        entry.update({f"{k}_std": float(g[k].std(ddof=1)) if len(g) > 1 else 0.0 for k in ("hard", "normal", "overall")})
        entry["n_seeds"] = int(len(g))
        entry["n_scored"] = int(g.n_scored.iloc[0]) if len(g) else 0
        entry["n_roadblocks"] = int(df[df.method == method].roadblock_id.nunique())
        out[method] = entry
    return out


def per_roadblock(df: pd.DataFrame, subsets=("hard", "normal", "normal_before", "normal_after")) -> pd.DataFrame:
    """Mean over seeds of each roadblock's subset ADE: index (roadblock, method), one column per subset."""
    g = df[df.subset.isin(subsets)].groupby(["roadblock_id", "method", "subset"]).ade.mean().unstack("subset")
    return g.reindex(columns=[s for s in subsets if s in g.columns])


def coverage_warnings(df: pd.DataFrame) -> list[str]:
    """One line per method evaluated on other roadblocks than the frozen planner (rows left by an earlier or partial
    run): its means are not comparable with the others'."""
    frozen = set(df[df.method == "frozen"].roadblock_id)
    if not frozen:
        return []
    lines = []
    for method in method_order(df.method.unique()):
        rbs = set(df[df.method == method].roadblock_id)
        if rbs != frozen:
            lines.append(f"`{method}` was evaluated on {len(rbs)} roadblocks, frozen on {len(frozen)}: its rows come "
                         "from another run; rerun it to compare")
    return lines


def gate_rates(df: pd.DataFrame) -> dict[str, dict[str, float]]:
    """{method: {hard_on, normal_on, balanced_accuracy}} for every method whose prompts a per-frame rule applied:
    the share of the split's hard and normal frames the rule gave the prompts (mean over seeds), scored against
    the evaluation labels."""
    out = {}
    for method in method_order(df.method.unique()):
        g = df[df.method == method]
        if not g.subset.isin(["hard_gated_on", "normal_gated_on"]).any():  # no rule: every frame got the prompts
            continue
        rates = []
        for _, s in g.groupby("seed"):
            n = {k: int(s[s.subset == k].n_frames.sum()) for k in ("hard", "normal", "hard_gated_on", "normal_gated_on")}
            hard_on = n["hard_gated_on"] / n["hard"] if n["hard"] else float("nan")
            normal_on = n["normal_gated_on"] / n["normal"] if n["normal"] else float("nan")
            rates.append((hard_on, normal_on))
        hard_on, normal_on = (float(np.mean(v)) for v in zip(*rates))
        out[method] = {"hard_on": hard_on, "normal_on": normal_on,
                       "balanced_accuracy": (hard_on + 1 - normal_on) / 2}
    return out


def relative(value: float, reference: float) -> str:
    if not np.isfinite(value) or not np.isfinite(reference) or reference == 0:
        return "-"
    return f"{(value / reference - 1) * 100:+.1f}%"


# Table 3's columns: the frames as recorded, then each kind of shift pooled over its conditions (frame-weighted)
SHIFT_KINDS = (("matched", ("clear",)), ("shifted, edited", ("rain/edited", "dusk/edited")),
               ("shifted, world", ("rain/world", "dusk/world")))


def condition_means(df: pd.DataFrame) -> dict[str, dict[str, dict[str, float]]]:
    """{column: {method: means}} for Table 3, over the views the rows hold (``read_evaluation(view=None)``): the
    matched (clear) frames, each shift kind pooled over its conditions, and each shifted view alone."""
    out = {}
    have = set(df.view)
    for name, views in SHIFT_KINDS:
        present = [v for v in views if v in have]
        if present:
            out[name] = method_means(df[df.view.isin(present)])
    for v in sorted(have - {"clear"}):
        out[v] = method_means(df[df.view == v])
    return out
