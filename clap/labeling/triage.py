"""Lossless triage: a route is sent to a labeler only if empirical validation could keep one of its segments.

Validation keeps a segment iff its mean ADE exceeds the route's mean ADE by delta. A mean above a threshold needs
one frame above it, so a route none of whose frames exceeds its own mean plus delta can never keep a segment:
labeling it would be paid for and thrown away. Frames without a prediction (no full planner window) count for
neither the mean nor the test, as in validation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pyarrow.dataset as pads

from clap.catalog import Catalog
from clap.errors import ClapError


# Only splits whose labels pass empirical validation can lose nothing by triage: the test split's labels are the
# labeler's segments alone (clap.partition.settings.PartitionSettings.validate_test), so its routes are all sent
TRIAGED_SPLITS = frozenset({"trainval"})


def frozen_ade(catalog: Catalog, backbone_hash: str, splits: Sequence[str]) -> dict[str, float]:
    """The frozen planner's ADE@4s per sample token (the ``predictions`` table, method ``frozen``)."""
    if catalog.version("predictions") is None:
        raise ClapError(f"no predictions in the catalog at {catalog.root}; run `clap planner predict` first")
    flt = (pads.field("method") == "frozen") & (pads.field("backbone_hash") == backbone_hash) \
        & pads.field("split").isin(list(splits))
    df = catalog.read_table("predictions", filter=flt, columns=["token", "ade"]).to_pandas()
    if df.empty:
        raise ClapError(f"the predictions table has no frozen rows of planner {backbone_hash} for splits "
                        f"{', '.join(splits)}; run `clap planner predict --split ...` for them")
    return dict(zip(df.token, df.ade.astype(float)))


def route_ades(tokens: Sequence[str], ade: Mapping[str, float]) -> np.ndarray:
    """(len(tokens),) ADE per route frame, NaN where the frame has no prediction."""
    return np.array([ade.get(t, np.nan) for t in tokens], dtype=np.float64)


def worth_sending(tokens: Sequence[str], ade: Mapping[str, float], delta: float) -> bool:
    values = route_ades(tokens, ade)
    known = values[~np.isnan(values)]
    return known.size > 0 and bool((known > known.mean() + delta).any())
