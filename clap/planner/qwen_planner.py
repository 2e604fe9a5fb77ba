"""A frozen Qwen2.5-VL / Qwen3-VL as the pipeline's planner: read from a local folder, a trajectory decoder trained on
its frozen features (or one a user provides), stored as a ``planners`` row that rebuilds it.

The VLM never trains: ``train_decoder`` reads every ``pretrain`` frame once through the frozen model (its own image
processor and tokenizer, clap.planner.qwen_inputs) and fits only the decoder on the query rows' final hidden
states. The row records the folder, the template, the prompt-slot and query token ids and the decoder's config;
``load_qwen_planner`` rebuilds the same backbone, and clap.planner.loading checks its weights hash.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.hashing import stable_hash
from clap.planner.artifacts import PlannerRef, save_planner
from clap.planner.data import load_split
from clap.planner.pretrain import lineage_of, training_machine
from clap.planner.qwen_inputs import QUERY_TOKEN, SLOT_TOKEN, QwenFrameEncoder
from clap.planner.qwen_settings import QwenPlannerSettings, QwenTemplate
from clap.planner.qwen_vl import (
    LinearTrajectoryDecoder,
    MLPTrajectoryDecoder,
    PromptTokens,
    QwenVLBackbone,
)
from clap.planner.train import trajectory_loss
from clap.progress import progress

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def check_model_dir(model_dir: str | Path, family: str) -> Path:
    """The folder, resolved, or a one-line error saying what is missing: weights are read from here only."""
    path = Path(model_dir).expanduser()
    if not path.is_dir():
        raise ClapError(f"--model-dir {path} is not a folder; point it at a saved Hugging Face {family} model")
    config = path / "config.json"
    if not config.is_file():
        raise ClapError(f"{path} holds no config.json: not a saved Hugging Face model folder")
    model_type = json.loads(config.read_text()).get("model_type")
    if model_type != family:
        raise ClapError(f"{path} holds a {model_type!r} model, not the {family} that --backbone asks for")
    for name, what in (("tokenizer_config.json", "tokenizer"), ("preprocessor_config.json", "image processor")):
        if not (path / name).is_file():
            raise ClapError(f"{path} has no {name}: save the model's {what} beside its weights")
    if not any(path.glob("*.safetensors")) and not any(path.glob("*.bin")):
        raise ClapError(f"{path} holds no weights (*.safetensors or *.bin)")
    return path.resolve()


@dataclass(frozen=True)
class VLMParts:
    """A VLM, its tokenizer (with the prompt-slot and query tokens) and its image processor."""

    model: object
    tokenizer: object
    image_processor: object
    tokens: PromptTokens

    @classmethod
    def of(cls, model, tokenizer, image_processor) -> "VLMParts":
        # the prompt slot and the trajectory queries get reserved tokens; Qwen's embedding matrix has rows past the
        # tokenizer's vocabulary, so no resize is needed (QwenVLBackbone checks the ids fit)
        missing = [t for t in (SLOT_TOKEN, QUERY_TOKEN) if t not in tokenizer.get_vocab()]
        if missing:
            tokenizer.add_special_tokens({"additional_special_tokens": missing}, replace_extra_special_tokens=False)
        tokens = PromptTokens(slot=tokenizer.convert_tokens_to_ids(SLOT_TOKEN),
                              query=tokenizer.convert_tokens_to_ids(QUERY_TOKEN))
        return cls(model, tokenizer, image_processor, tokens)

    def backbone(self, template: QwenTemplate, decoder: torch.nn.Module) -> QwenVLBackbone:
        """The frozen backbone over these parts, reading the world's frames through ``template``."""
        def tokenize(text: str) -> list[int]:
            return self.tokenizer.encode(text, add_special_tokens=False)

        encoder = QwenFrameEncoder(self.image_processor, self.tokenizer, template, self.tokens)
        return QwenVLBackbone(self.model, decoder, self.tokens, tokenizer=tokenize, encoder=encoder)


def load_parts(model_dir: Path, family: str, dtype: str = "float32") -> VLMParts:
    """The VLM, tokenizer and image processor of a checked local folder (``check_model_dir``), never the network."""
    from transformers import AutoImageProcessor, AutoTokenizer
    from transformers.models.auto.modeling_auto import AutoModelForImageTextToText
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()  # the pipeline draws its own bars, and scheduled runs' logs stay clean
    model = AutoModelForImageTextToText.from_pretrained(model_dir, local_files_only=True, dtype=_DTYPES[dtype])
    tokenizer = AutoTokenizer.from_pretrained(model_dir, local_files_only=True)
    image_processor = AutoImageProcessor.from_pretrained(model_dir, local_files_only=True)
    return VLMParts.of(model, tokenizer, image_processor)


def make_decoder(d_model: int, n_queries: int, hidden: int) -> torch.nn.Module:
    return MLPTrajectoryDecoder(d_model, n_queries, hidden) if hidden else LinearTrajectoryDecoder(d_model, n_queries)


def decoder_from_state(state: dict[str, torch.Tensor], d_model: int, n_queries: int, source: str) -> torch.nn.Module:
    """A decoder from its saved tensors: ``proj.*`` is the linear decoder, ``hidden.*`` and ``out.*`` the MLP."""
    if "proj.weight" in state:
        decoder = LinearTrajectoryDecoder(d_model, n_queries)
    elif "hidden.weight" in state:
        decoder = MLPTrajectoryDecoder(d_model, n_queries, state["hidden.weight"].shape[0])
    else:
        raise ClapError(f"{source}: expected a trajectory decoder's tensors (proj.weight, or hidden.weight and "
                        f"out.weight), got {sorted(state)[:4]}")
    try:
        decoder.load_state_dict({k: v.float() for k, v in state.items()})
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1].strip()
        raise ClapError(f"{source}: the decoder does not fit this model's {n_queries} query rows of width "
                        f"{d_model}: {first}") from None
    return decoder


@torch.no_grad()
def _features(backbone: QwenVLBackbone, data, batch_size: int, show_progress) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, n_queries, d) the frozen VLM's query rows and (N, 8, 3) the constant-velocity prior, once per frame."""
    rows, bases = [], []
    with progress("read VLM features", len(data), show_progress) as advance:
        for start in range(0, len(data), batch_size):
            idx = np.arange(start, min(start + batch_size, len(data)))
            emb = backbone.embed(backbone.inputs(data, idx))
            rows.append(backbone.query_rows(emb).float().cpu())
            bases.append(emb.base.float().cpu())
            advance(len(idx))
    return torch.cat(rows), torch.cat(bases)


def _fit_decoder(decoder: torch.nn.Module, rows: torch.Tensor, base: torch.Tensor, future: torch.Tensor,
                 settings: QwenPlannerSettings, show_progress) -> list[float]:
    gen = torch.Generator().manual_seed(settings.seed)
    decoder.requires_grad_(True)  # the backbone froze every weight it holds, the decoder's too
    opt = torch.optim.AdamW(decoder.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    losses = []
    decoder.train()
    with progress("train trajectory decoder", settings.epochs, show_progress) as advance:
        for _ in range(settings.epochs):
            total = 0.0
            for idx in torch.randperm(len(rows), generator=gen).split(settings.batch_size):
                loss = trajectory_loss(decoder(rows[idx]) + base[idx], future[idx], settings.heading_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.item() * len(idx)
            losses.append(total / len(rows))
            advance()
    decoder.eval()
    return losses


# tokens left free beyond the longest text seen when the template is sized: a frame elsewhere can take a few more
# (a sign character, a longer command)
_SUFFIX_MARGIN = 8


def train_decoder(catalog: Catalog, family: str, model_dir: str | Path, settings: QwenPlannerSettings, code: str,
                  decoder_file: str | Path | None = None, notices: list[list[str]] = (),
                  show_progress: bool | None = None) -> PlannerRef:
    """Freeze the VLM in ``model_dir``, fit a trajectory decoder on the ``pretrain`` frames (or take the one in
    ``decoder_file``) and store the planner; returns its reference. ``notices``: the hint words any roadblock's
    notice may insert, so the template leaves room for the longest."""
    path = check_model_dir(model_dir, family)
    parts = load_parts(path, family, settings.dtype)
    text = parts.model.config.get_text_config()
    d_model, n_queries = text.hidden_size, settings.template.n_queries
    torch.manual_seed(settings.seed)
    if decoder_file is not None:
        if not Path(decoder_file).is_file():
            raise ClapError(f"--decoder {decoder_file} is not a file")
        decoder = decoder_from_state(load_file(str(decoder_file)), d_model, n_queries, str(decoder_file))
    else:
        decoder = make_decoder(d_model, n_queries, settings.decoder_hidden)
    t0 = time.perf_counter()
    losses: list[float] = []
    unit = int(getattr(parts.image_processor, "patch_size", 14)) * int(getattr(parts.image_processor, "merge_size", 2))
    template = settings.template.resolved(unit)
    data = load_split(catalog, "pretrain", template.cameras, show_progress=show_progress)
    if template.suffix_tokens is None:
        encoder = QwenFrameEncoder(parts.image_processor, parts.tokenizer, template, parts.tokens)
        longest = encoder.longest_suffix(data, list(notices))
        template = dataclasses.replace(template, suffix_tokens=longest + _SUFFIX_MARGIN)
    backbone = parts.backbone(template, decoder)
    if decoder_file is None:
        rows, base = _features(backbone, data, settings.feature_batch, show_progress)
        losses = _fit_decoder(decoder, rows, base, data.future, settings, show_progress)
    decoder.requires_grad_(False)
    seconds = time.perf_counter() - t0
    config = {"template": template.to_dict(), "tokens": {"slot": parts.tokens.slot,
                                                                  "query": parts.tokens.query},
              "decoder_hidden": decoder.hidden.out_features if hasattr(decoder, "hidden") else 0,
              "dtype": settings.dtype}
    lineage = lineage_of("tasks.vlm.pretrain_vlm", catalog, code, stable_hash(dataclasses.asdict(settings)),
                         ("samples", "frames"), n_samples=len(data), model_dir=str(path),
                         decoder_file=str(decoder_file) if decoder_file else None, **training_machine())
    n_parameters = sum(p.numel() for p in backbone.parameters())
    return save_planner(catalog, family, decoder.state_dict(), config, backbone.weights_hash(), n_parameters,
                        dataclasses.asdict(settings), "pretrain", losses, seconds, lineage, model_dir=str(path),
                        name=path.name)


def load_qwen_planner(ref: PlannerRef, decoder_state: dict[str, torch.Tensor]) -> QwenVLBackbone:
    """The backbone a ``planners`` row of a Qwen kind describes, from its folder and the stored decoder."""
    if ref.model_dir is None:
        raise ClapError(f"planner {ref.backbone_hash} ({ref.kind}) records no model folder")
    config = ref.config
    path = check_model_dir(ref.model_dir, ref.kind)
    parts = load_parts(path, ref.kind, config["dtype"])
    recorded = PromptTokens(**config["tokens"])
    if parts.tokens != recorded:
        raise ClapError(f"{path}'s tokenizer gives the prompt tokens {parts.tokens}, not the {recorded} planner "
                        f"{ref.backbone_hash} was trained with: another tokenizer than before")
    template = QwenTemplate(**{k: tuple(v) if isinstance(v, list) else v for k, v in config["template"].items()})
    d_model = parts.model.config.get_text_config().hidden_size
    decoder = decoder_from_state(decoder_state, d_model, template.n_queries, ref.weights_path)
    return parts.backbone(template, decoder)
