"""Scoring pairs on a roadblock's held-out frames: every pair of one decision sees the same frames, loaded once."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from clap.catalog import Catalog, FileRef
from clap.evaluate.frame_safety import FrameSafety, SafetyInputs
from clap.evaluate.predict import predict_frames
from clap.partition.frames import EvalProtocol, load_frames
from clap.planner.artifacts import PlannerRef
from clap.planner.loading import load_backbone
from clap.promote.registry import Pair
from clap.promote.rule import Scores
from clap.prompting.prompt_set import load_prompts


class PairScorer(Protocol):
    def __call__(self, roadblock_id: str, partition_version: int, pairs: list[Pair]) -> list[Scores]:
        """Each pair's scores on ``roadblock_id``'s held-out frames of ``partition_version``, in order."""
        ...


def scores_of(ade: np.ndarray, challenging: np.ndarray, safety: FrameSafety | None = None) -> Scores:
    hard, normal = ade[challenging], ade[~challenging]
    collisions = safety.subset(np.ones(len(ade), dtype=bool)) if safety is not None else {}
    return Scores(float(hard.mean()) if len(hard) else float("nan"),
                  float(normal.mean()) if len(normal) else float("nan"), int(len(hard)), int(len(normal)),
                  collisions.get("collision_rate"), int(collisions.get("n_scored", 0)))


class HeldOutScorer:
    """The real scorer: the frozen backbone, each pair's prompts spliced in at its own layer, on the held-out frames
    of ``protocol`` (test: the test split; validation: the held-out traversal) labelled by ``source``."""

    def __init__(self, catalog: Catalog, planner: PlannerRef, protocol: EvalProtocol, source: str = "oracle",
                 validation_version: int | None = None) -> None:
        self.catalog, self.planner, self.protocol, self.source = catalog, planner, protocol, source
        self.validation_version = validation_version
        self._model = None

    def __call__(self, roadblock_id: str, partition_version: int, pairs: list[Pair]) -> list[Scores]:
        if self._model is None:
            self._model = load_backbone(self.catalog, self.planner)
        model = self._model
        held = load_frames(self.catalog, model.cameras, partition_version, [roadblock_id], "eval", self.protocol,
                           self.validation_version, source=self.source)
        scenes = SafetyInputs.load(self.catalog, held.data.tokens)  # collisions need the boxes, not the map
        out = []
        for pair in pairs:
            pset = None
            if not pair.frozen:
                ref = FileRef("prompt_weights", pair.path, pair.path.rsplit("/", 1)[-1].split(".")[0], 0)
                pset = load_prompts(self.catalog, ref, pair.method)
            pred = predict_frames(model, held.data, pset, pair.layer if pair.layer is not None else 0)
            out.append(scores_of(pred.ade, held.challenging, scenes.score(held.data.tokens, pred.trajectory)))
        if model.weights_hash() != self.planner.backbone_hash:
            raise RuntimeError(f"scoring {roadblock_id}: the frozen backbone's weights changed")
        return out
