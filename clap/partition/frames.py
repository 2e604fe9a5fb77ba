"""The frames one prompt run sees: a roadblock's training pool and its held-out frames, with labels.

Labels come only from the ``partition`` table (whatever produced it) and the
``validation_split`` table; the phase of a normal frame (before / after the
roadblock's event) is derived from the challenging frames of the same drive, so
it needs no oracle either.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd
import pyarrow.dataset as pads
import torch

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.planner.data import CLEAR, CameraSizes, ImageView, NoImagesError, PlannerData, load_split

MERGED = "__merged__"  # the scope of one prompt set trained on every roadblock at once
# How a run holds frames out. "test": train on every trainval frame, evaluate on the test split (the numbers we
# report). "validation": train on the validation split's train role, evaluate on its held-out traversal (where
# method choices are made; no test frame is read).
EvalProtocol = Literal["test", "validation"]
PROTOCOLS: tuple[EvalProtocol, ...] = ("test", "validation")


def eval_split(protocol: EvalProtocol) -> str:
    """The split a protocol's evaluation rows are written under: ``test`` or ``val``."""
    return "test" if protocol == "test" else "val"


@dataclass(frozen=True)
class LabelledFrames:
    data: PlannerData
    challenging: np.ndarray  # (N,) bool
    fine_codes: np.ndarray  # (N,) int64, 0 = normal
    phase: np.ndarray  # (N,) str: challenging, before, after, during, no_event
    fine_names: tuple[str, ...] = ("normal",)  # code -> fine label

    def __len__(self) -> int:
        return len(self.data)

    def where(self, roadblock_id: str) -> np.ndarray:
        return np.array([i for i, r in enumerate(self.data.roadblock_ids) if r == roadblock_id], dtype=np.int64)

    def torch_labels(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.from_numpy(self.challenging[idx]), torch.from_numpy(self.fine_codes[idx])


def read_partition(catalog: Catalog, version: int | None = None, source: str = "oracle") -> pd.DataFrame:
    """The partition rows of one ``source`` (the table holds every source's rows side by side)."""
    if catalog.version("partition") is None:
        raise ClapError(f"no partition in the catalog at {catalog.root}; build one first (`clap prompts train` does)")
    part = catalog.read_table("partition", version=version).to_pandas()
    part = part[part.source == source]
    if part.empty:
        raise ClapError(f"the partition at version {version} has no rows of source {source!r}")
    if part.token.duplicated().any():
        raise ClapError(f"partition source {source!r} lists {int(part.token.duplicated().sum())} tokens twice")
    return part


def ingested_only(catalog: Catalog, partition: pd.DataFrame) -> pd.DataFrame:
    """The partition rows whose frame is an ingested sample. An oracle labels every frame of its world, and a
    catalog may hold only the logs delivered so far: a roadblock is trained and edited on the frames it has."""
    tokens = catalog.read_table("samples", columns=["token"]).column("token").to_pylist()
    return partition[partition.token.isin(set(tokens))]


def _training_rows(partition: pd.DataFrame, roles: pd.DataFrame | None) -> pd.DataFrame:
    """The partition's training frames: all of trainval, or (with the validation split's roles) its train role."""
    tv = partition[partition.split == "trainval"]
    if roles is None:
        return tv
    role = tv.token.map(roles.set_index("token").role)
    return tv[role == "train"]


def roadblocks_of(partition: pd.DataFrame, roles: pd.DataFrame | None = None) -> list[str]:
    """Roadblocks whose training frames hold both challenging and normal frames (SupCon and d* need both).

    With the validation split's ``roles`` (the validation protocol), the training frames are the train role, and a
    roadblock also needs a held-out traversal (a non-empty val role).
    """
    held = set()
    if roles is not None:
        tv = partition[partition.split == "trainval"]
        held = set(tv.roadblock_id[tv.token.map(roles.set_index("token").role) == "val"])
    both = _training_rows(partition, roles).groupby("roadblock_id").is_challenging.agg(["any", "all"])
    eligible = sorted(both.index[both["any"] & ~both["all"]])
    return eligible if roles is None else [rb for rb in eligible if rb in held]


def training_frame_counts(partition: pd.DataFrame, roles: pd.DataFrame | None = None) -> dict[str, int]:
    """Training frames per roadblock, as ``roadblocks_of`` counts them."""
    return {str(k): int(v) for k, v in _training_rows(partition, roles).roadblock_id.value_counts().items()}


def _phases(frames: pd.DataFrame) -> np.ndarray:
    """Per frame: 'challenging', or for a normal frame where it lies against its drive's challenging frames."""
    out = np.where(frames.is_challenging, "challenging", "no_event").astype(object)
    for _, g in frames.groupby(["log_name", "roadblock_id"], sort=False):
        hard = g.timestamp_us[g.is_challenging]
        if hard.empty:
            continue
        first, last = hard.min(), hard.max()
        normal = g[~g.is_challenging]
        pos = frames.index.get_indexer(normal.index)
        out[pos] = np.where(normal.timestamp_us < first, "before",
                            np.where(normal.timestamp_us > last, "after", "during"))
    return out.astype(str)


def load_frames(catalog: Catalog, cameras: CameraSizes, partition_version: int, roadblock_ids: list[str],
                which: Literal["train", "eval"], protocol: EvalProtocol, validation_version: int | None = None,
                show_progress: bool | None = False, source: str = "oracle", view: ImageView = CLEAR) -> LabelledFrames:
    """A protocol's training frames (``which='train'``) or its held-out frames (``which='eval'``) of
    ``roadblock_ids``, images decoded at ``cameras``.

    ``test``: train on every trainval frame, evaluate on test.
    ``validation``: train on the validation split's train role, evaluate on its val role.
    ``source``: the partition source whose labels the frames carry.
    ``view``: the pixels (clear, the world's own weather, an editor's kept edits: frames whose edit the gate
    rejected are left out).
    """
    if protocol not in PROTOCOLS:
        raise ClapError(f"unknown protocol {protocol!r}; expected one of {PROTOCOLS}")
    part = read_partition(catalog, partition_version, source)
    if source == "oracle":
        # the oracle labels its whole world; the catalog may hold only the logs delivered so far. A labeler's
        # partition is built from this catalog, so a token of it without a sample is a real mismatch (below)
        part = ingested_only(catalog, part)
    part = part[part.roadblock_id.isin(roadblock_ids)]
    split = "test" if (protocol == "test" and which == "eval") else "trainval"
    part = part[part.split == split]
    if protocol == "validation":
        if catalog.version("validation_split") is None:
            raise ClapError(f"no validation_split in the catalog at {catalog.root}")
        roles = catalog.read_table("validation_split", version=validation_version).to_pandas()
        keep = roles[roles.role == ("train" if which == "train" else "val")].token
        part = part[part.token.isin(set(keep))]
    if part.empty:
        role = f", role {'train' if which == 'train' else 'val'} of the validation split" if protocol == "validation" else ""
        raise ClapError(f"no {split} frames{role} for roadblocks {', '.join(roadblock_ids[:3])}"
                        f"{' ...' if len(roadblock_ids) > 3 else ''} in partition v{partition_version}")
    data = load_split(catalog, split, cameras, roadblocks=set(roadblock_ids), show_progress=show_progress, view=view)
    tokens = set(part.token)
    data = data.subset([i for i, t in enumerate(data.tokens) if t in tokens])
    if view.source == "edited":
        if not len(data):
            raise NoImagesError(f"no kept {view.label} edits of the {split} frames of roadblocks "
                            f"{', '.join(roadblock_ids[:3])}; run `clap augment` on them first")
    elif len(data) != len(tokens):
        missing = len(tokens) - len(data)
        raise ClapError(f"{missing} partition tokens of split {split!r} have no planner sample in the catalog; "
                        "was the partition built for another ingestion?")
    samples = catalog.read_table("samples", filter=pads.field("split") == split).to_pandas()
    meta = (pd.DataFrame({"token": data.tokens})
            .merge(part[["token", "is_challenging", "fine_label"]], on="token", how="left")
            .merge(samples[["token", "log_name", "timestamp_us", "roadblock_id"]], on="token", how="left"))
    labels = meta.fine_label.where(meta.is_challenging, "normal").fillna("challenging")
    names = ["normal", *sorted(set(labels) - {"normal"})]  # code 0 is "normal"
    codes = labels.map({name: i for i, name in enumerate(names)}).to_numpy(np.int64)
    return LabelledFrames(data, meta.is_challenging.to_numpy(bool), codes, _phases(meta), tuple(names))


def concat_frames(parts: list[LabelledFrames]) -> LabelledFrames:
    """Several views of training frames as one pool (fine-label codes re-mapped onto one vocabulary)."""
    if len(parts) == 1:
        return parts[0]
    names = ["normal", *sorted({n for p in parts for n in p.fine_names} - {"normal"})]
    codes = np.concatenate([np.array([names.index(p.fine_names[c]) for c in p.fine_codes], np.int64) for p in parts])
    d = [p.data for p in parts]
    data = PlannerData(sum((x.tokens for x in d), []), sum((x.roadblock_ids for x in d), []),
                       torch.cat([x.front for x in d]), torch.cat([x.side for x in d]),
                       torch.cat([x.command for x in d]), torch.cat([x.ego for x in d]),
                       torch.cat([x.history for x in d]), torch.cat([x.future for x in d]))
    return LabelledFrames(data, np.concatenate([p.challenging for p in parts]), codes,
                          np.concatenate([p.phase for p in parts]), tuple(names))


def assert_no_test_frames(catalog: Catalog, tokens: list[str], what: str) -> None:
    """Refuse training on any frame the frames table places in the test split, whatever view or table named it:
    edited test frames are for evaluation only."""
    test = catalog.read_table("frames", filter=pads.field("split") == "test", columns=["token"]).column(0)
    leaked = sorted(set(tokens) & set(test.to_pylist()))
    if leaked:
        raise ClapError(f"{what}: {len(leaked)} training frames are test frames (e.g. {leaked[0]}); test frames, "
                        "edited or not, are used only for evaluation")
