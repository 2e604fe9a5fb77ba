"""Hugging Face Qwen-VL models (Qwen2.5-VL, Qwen3-VL) as a CLAP ``Backbone``.

The frozen VLM is the model's own code, unchanged; this adapter only decides
what goes into the language model's input rows and where the readout comes from.

Batch format (what ``embed`` reads; one frame per row, every row laid out by one template):

    input_ids       (B, T) long: the processor's tokens of the chat template, image pads already expanded
                    (``image_token_id`` x tokens per image), in this order:
                    [system text, vision_start, image pads, vision_end, ... per camera]  -> prefix
                    [exactly one ``tokens.slot`` token]                                 -> prompt slot
                    [command and ego status as text, hints, ``n`` x ``tokens.query``]   -> suffix
                    The slot sits at the same column in every row (format numbers at a fixed width, or batch
                    frames by template length); no padding. The trailing run of query tokens are the trajectory
                    query rows; their count is the Embedded's ``n_queries``.
    pixel_values    the processor's flattened patches of all B * n_images images, frame-major
                    ((sum of t*h*w over the images), C * temporal_patch * patch * patch)
    image_grid_thw  (B * n_images, 3) long, frame-major, the same number of images in every frame
    ego             optional (B, 4) vx, vy, ax, ay: the constant-velocity prior the decoder's output is added to
                    (zeros without it)

Token types (text 0 / image 1), which Qwen's M-RoPE needs, are derived from ``input_ids``.

How a forward is built (``run``):
1. The prompt slot is expanded to one ``tokens.slot`` placeholder per prompt row, and the model's own
   ``get_rope_index`` computes the 3-D M-RoPE position ids of that full sequence (prefix, every
   placeholder, suffix). Dropped prompts then lose their rows; every other row keeps its id.
2. The rows are embedded with the model's own ``embed_tokens`` and image-feature scatter (``embed``), and the
   placeholder rows are replaced by the prompt tensors (``_splice_prompts``): the model never sees an id-less row.
3. The language model runs on those rows with the explicit position ids; a masked prompt gets an additive 4-D
   attention mask (its columns closed for every query but its own rows), which the model passes through unchanged.
   With a prefix cache, only the rows after the prefix run, on a copy of the cached keys/values.
4. Readout (research/journal.md): h = mean over the suffix rows (every row after the prompts) of
   ``hidden_states[layer + 1]`` in fp32, the output of decoder block ``layer``. Hugging Face by default overwrites
   the last entry of ``hidden_states`` with the final-normed output; we ask for the untied one
   (``tie_last_hidden_states=False``) so the last layer means the same as every other.
5. The trajectory comes from an injected decoder on the final (normed) hidden states of the query rows.

Qwen3-VL adds DeepStack: features of intermediate vision layers are added to the visual rows' hidden states after
the first decoder blocks. Those rows are in the prefix, so this adapter passes them in the full forward and in
``cache_prefix``, and never after it.
"""

from __future__ import annotations

import hashlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn
from transformers.cache_utils import DynamicCache
from transformers.modeling_utils import PreTrainedModel

from clap.errors import ClapError
from clap.planner.backbone import BackboneOutput, Capability, Embedded
from clap.planner.data import CameraSizes, PlannerData
from clap.planner.reference import constant_velocity_prior

SUPPORTED_MODEL_TYPES = ("qwen2_5_vl", "qwen3_vl")
Tokenizer = Callable[[str], list[int]]  # text -> token ids, no special tokens added


@dataclass(frozen=True, slots=True)
class PromptTokens:
    """Reserved token ids the template uses.

    With a real tokenizer, add them as special tokens (``tokenizer.add_special_tokens({"additional_special_tokens":
    ["<|clap_prompt|>", "<|traj_query|>"]})``): Qwen's embedding matrices have unused rows past the tokenizer's
    vocabulary, so no resize is needed. The slot row's embedding is always replaced; the query rows' embedding is
    whatever the checkpoint holds for that id.
    """

    slot: int  # marks the prompt slot; run() expands it to one placeholder per prompt row
    query: int  # the trajectory query rows at the end of the template

    def __post_init__(self) -> None:
        if self.slot == self.query:
            raise ValueError(f"the prompt slot and query tokens need different ids, both are {self.slot}")


@dataclass(frozen=True)
class FrameLayout:
    """What the prefix looks like to Qwen's position and DeepStack code; sliced with the frames."""

    prefix_ids: torch.Tensor  # (B, P) long
    visual_mask: torch.Tensor  # (B, P) bool, True at image-token rows
    image_grid_thw: torch.Tensor  # (B, n_images, 3) long: t, h, w patches of each image
    deepstack: tuple[torch.Tensor, ...]  # Qwen3-VL: per DeepStack layer (B, V, d) features of the V visual rows

    def select(self, idx: torch.Tensor) -> "FrameLayout":
        return FrameLayout(self.prefix_ids[idx], self.visual_mask[idx], self.image_grid_thw[idx],
                           tuple(f[idx] for f in self.deepstack))


@dataclass(frozen=True)
class QwenVLEmbedded(Embedded):
    """``Embedded`` plus the token ids Qwen's position code reads."""

    suffix_ids: torch.Tensor  # (B, S) long
    layout: FrameLayout

    def select(self, idx: torch.Tensor) -> "QwenVLEmbedded":
        return QwenVLEmbedded(self.prefix[idx], self.suffix[idx], self.n_queries, self.base[idx],
                              self.suffix_ids[idx], self.layout.select(idx))


@dataclass(frozen=True)
class QwenVLPrefixCache:
    """Keys/values of the prefix rows at every decoder layer, and their pooled visual rows.

    The prefix precedes every prompt, so under causal attention none of this depends on the prompts: it is computed
    once per frame. A ``DynamicCache`` is mutated in place by every forward, so ``run`` builds a fresh one from these
    tensors each time; the tensors themselves are never written (the cache concatenates into new ones).
    """

    kv: tuple[tuple[torch.Tensor, torch.Tensor], ...]  # per layer: (B, kv_heads, P, head_dim) each
    visual: tuple[torch.Tensor, ...]  # per layer: (B, d) fp32 mean over the visual rows
    layout: FrameLayout
    length: int  # P

    def select(self, idx: torch.Tensor) -> "QwenVLPrefixCache":
        return QwenVLPrefixCache(tuple((k[idx], v[idx]) for k, v in self.kv), tuple(v[idx] for v in self.visual),
                                 self.layout.select(idx), self.length)


class LinearTrajectoryDecoder(nn.Module):
    """The smallest decoder the adapter accepts: all query rows -> one linear map -> (B, 8, 3).

    Real planners inject their own (an MLP head, a diffusion or flow-matching denoiser conditioned on these rows).
    """

    def __init__(self, d_model: int, n_queries: int) -> None:
        super().__init__()
        self.n_queries = n_queries
        self.proj = nn.Linear(n_queries * d_model, 8 * 3)

    def forward(self, query_rows: torch.Tensor) -> torch.Tensor:  # (B, n_queries, d) -> (B, 8, 3)
        return self.proj(query_rows.flatten(1)).view(-1, 8, 3)


class MLPTrajectoryDecoder(nn.Module):
    """All query rows -> a hidden layer -> (B, 8, 3): a decoder with room to read a real VLM's features."""

    def __init__(self, d_model: int, n_queries: int, hidden: int = 256) -> None:
        super().__init__()
        self.n_queries = n_queries
        self.hidden = nn.Linear(n_queries * d_model, hidden)
        self.out = nn.Linear(hidden, 8 * 3)

    def forward(self, query_rows: torch.Tensor) -> torch.Tensor:  # (B, n_queries, d) -> (B, 8, 3)
        return self.out(torch.nn.functional.gelu(self.hidden(query_rows.flatten(1)))).view(-1, 8, 3)


class QwenVLBackbone(nn.Module):
    """Implements ``clap.planner.backbone.Backbone`` over a frozen Qwen2.5-VL / Qwen3-VL.

    ``model`` is a ``Qwen2_5_VLForConditionalGeneration`` / ``Qwen3VLForConditionalGeneration`` or their base
    ``*Model``; only the base model is kept (the LM head is never used). Every weight, the decoder's included, is
    frozen here: prompts are the only thing a caller trains. ``encoder`` (clap.planner.qwen_inputs) turns the
    world's frames into the model's batch; without one the backbone reads batches a caller built.

    It cannot cache a prompt with the prefix (M-RoPE positions come from token ids), take deep prompts, or stop after
    the readout block (Hugging Face's decoder runs every layer).
    """

    capabilities = frozenset({Capability.PREFIX_CACHE, Capability.PROMPT_ROW_READOUT, Capability.CAMERA_MEANS,
                              Capability.STATUS_ROWS})

    def __init__(self, model: PreTrainedModel, decoder: nn.Module, tokens: PromptTokens,
                 tokenizer: Tokenizer | None = None, notice_template: str = " Notice: {words}.",
                 encoder=None) -> None:
        super().__init__()
        model_type = getattr(model.config, "model_type", None)
        if model_type not in SUPPORTED_MODEL_TYPES:
            raise ValueError(f"expected a model of type {SUPPORTED_MODEL_TYPES}, got {model_type!r}")
        self.kind = model_type
        self.encoder = encoder
        self.vlm = model.base_model  # the ForConditionalGeneration's .model, or the base model itself
        if "mm_token_type_ids" not in inspect.signature(self.vlm.get_rope_index).parameters:
            raise ValueError("this adapter targets the transformers 5.x Qwen-VL API (get_rope_index with "
                             "mm_token_type_ids, cache=, tie_last_hidden_states); upgrade transformers")
        self.decoder = decoder
        self.tokens = tokens
        self.tokenizer = tokenizer
        self.notice_template = notice_template
        self.has_deepstack = model_type == "qwen3_vl"
        text = self.vlm.config.get_text_config()
        self.d_model, self.n_layers = text.hidden_size, text.num_hidden_layers
        self.image_token_id = self.vlm.config.image_token_id
        self.video_token_id = self.vlm.config.video_token_id
        vocab = self.language_model.embed_tokens.num_embeddings
        for name, token in (("slot", tokens.slot), ("query", tokens.query)):
            if not 0 <= token < vocab or token in (self.image_token_id, self.video_token_id):
                raise ValueError(f"the {name} token id {token} must be a free id inside the vocabulary "
                                 f"(0..{vocab - 1})")
        self.requires_grad_(False)
        self.eval()

    @property
    def language_model(self) -> nn.Module:
        return self.vlm.language_model

    # ------------------------------------------------------------ Backbone
    @property
    def cameras(self) -> CameraSizes:
        return self._encoder().template.cameras

    def inputs(self, data: PlannerData, idx, notice: list[list[str]] | None = None) -> dict[str, torch.Tensor]:
        """The frames through the model's own image processor and tokenizer (clap.planner.qwen_inputs); a notice
        is written into each frame's text."""
        batch = self._encoder()(data, idx, notice)
        device = self.language_model.embed_tokens.weight.device
        return {k: v.to(device) for k, v in batch.items()}

    def _encoder(self):
        if self.encoder is None:
            raise ClapError("this QwenVLBackbone has no frame encoder, so it cannot read the world's cameras; load "
                            "it with clap.planner.loading.load_backbone (or pass encoder=)")
        return self.encoder

    def weights_hash(self) -> str:
        """sha256 over every saved tensor of the VLM and the decoder (names, dtypes, shapes, bytes)."""
        h = hashlib.sha256()
        for name, tensor in sorted(self.state_dict().items()):
            t = tensor.detach().contiguous().reshape(-1)
            h.update(f"{name}:{t.dtype}:{tuple(tensor.shape)}".encode())
            # bytes via uint8 so bf16 weights hash too (numpy has no bfloat16)
            h.update(t.view(torch.uint8).cpu().numpy().tobytes())
        return h.hexdigest()[:16]

    def embed(self, batch: dict[str, torch.Tensor]) -> QwenVLEmbedded:
        ids = batch["input_ids"].long()
        slot_col, n_queries = self._check_template(ids)
        prefix_ids, suffix_ids = ids[:, :slot_col], ids[:, slot_col + 1:]
        visual_mask = prefix_ids == self.image_token_id
        b = ids.shape[0]
        grid = batch["image_grid_thw"].long()
        if grid.dim() != 2 or grid.shape[1] != 3 or grid.shape[0] % b:
            raise ValueError(f"image_grid_thw must be (B * n_images, 3) with B = {b}, got {tuple(grid.shape)}")
        merge = self.vlm.config.vision_config.spatial_merge_size
        per_row = (grid.prod(-1) // merge**2).view(b, -1).sum(1)
        if not torch.equal(per_row, visual_mask.sum(1)):
            raise ValueError(f"image tokens per frame {visual_mask.sum(1).tolist()} do not match image_grid_thw "
                             f"({per_row.tolist()})")
        embed_tokens = self.language_model.embed_tokens
        prefix = embed_tokens(prefix_ids)
        # the model's own vision tower and scatter (the same calls as its forward)
        image = self.vlm.get_image_features(batch["pixel_values"], grid, return_dict=True)
        features = torch.cat(image.pooler_output, dim=0).to(prefix.device, prefix.dtype)
        image_mask, _ = self.vlm.get_placeholder_mask(prefix_ids, inputs_embeds=prefix, image_features=features)
        prefix = prefix.masked_scatter(image_mask, features)
        deepstack: tuple[torch.Tensor, ...] = ()
        if self.has_deepstack:
            deepstack = tuple(torch.cat(f, dim=0).view(b, -1, self.d_model) for f in image.deepstack_features)
        ego = batch.get("ego")
        base = torch.zeros(b, 8, 3) if ego is None else constant_velocity_prior(ego.cpu())  # the prior is CPU code
        layout = FrameLayout(prefix_ids, visual_mask, grid.view(b, -1, 3), deepstack)
        return QwenVLEmbedded(prefix=prefix, suffix=embed_tokens(suffix_ids), n_queries=n_queries,
                              base=base.to(prefix.device), suffix_ids=suffix_ids, layout=layout)

    def status_rows(self, emb: QwenVLEmbedded) -> torch.Tensor:
        """See ``Backbone.status_rows``: the ego's status is text here, so one row, the mean embedding of the
        suffix's text tokens before the query tokens (the command, the ego status and history, the hints)."""
        return emb.suffix[:, :emb.suffix.shape[1] - emb.n_queries].float().mean(dim=1, keepdim=True)

    def camera_means(self, emb: QwenVLEmbedded, front_columns: int = 0) -> torch.Tensor:
        """See ``Backbone.camera_means``: each image's rows are its merged patches, row-major, in the template's
        camera order; every frame must have the same image sizes."""
        grid = emb.layout.image_grid_thw  # (B, n_images, 3)
        if not torch.equal(grid, grid[:1].expand_as(grid)):
            raise ValueError("camera_means needs the same image sizes in every frame of the batch")
        merge = self.vlm.config.vision_config.spatial_merge_size
        b, d = emb.prefix.shape[0], emb.prefix.shape[-1]
        counts = (grid[0].prod(-1) // merge**2).tolist()
        images = emb.prefix[emb.layout.visual_mask].float().view(b, -1, d).split(counts, dim=1)
        groups = [x.mean(dim=1) for x in images]
        if front_columns:
            t, h, w = grid[0, 0].tolist()
            first = images[0].reshape(b, t, h // merge, w // merge, d)
            groups += [c.mean(dim=(1, 2, 3)) for c in first.tensor_split(front_columns, dim=3)]
        return torch.stack(groups, dim=1)

    @torch.no_grad()
    def cache_prefix(self, emb: QwenVLEmbedded) -> QwenVLPrefixCache:
        layout = self._layout(emb, None)
        types = layout.visual_mask.int()
        positions, _ = self.vlm.get_rope_index(layout.prefix_ids, types,
                                               image_grid_thw=layout.image_grid_thw.flatten(0, 1))
        cache = DynamicCache(config=self.vlm.config.get_text_config())
        out = self.language_model(inputs_embeds=emb.prefix, position_ids=positions, cache=cache, use_cache=True,
                                  output_hidden_states=True, tie_last_hidden_states=False,
                                  **self._deepstack_kwargs(layout, extra_rows=0))
        kv = tuple((layer.keys, layer.values) for layer in out.cache.layers)
        visual = tuple(self._visual_mean(h, layout) for h in out.hidden_states[1:])
        return QwenVLPrefixCache(kv, visual, layout, emb.prefix.shape[1])

    def run(self, emb: QwenVLEmbedded, prompts: list[torch.Tensor] | None = None, layer: int | None = None,
            masked_prompts: tuple[int, ...] = (), dropped_prompts: tuple[int, ...] = (),
            cache: QwenVLPrefixCache | None = None, readout_only: bool = False,
            prompt_readout: bool = False) -> BackboneOutput:
        """See ``Backbone.run``; the steps are in the module docstring. ``readout_only`` is accepted and the whole
        model still runs (Hugging Face's decoder has no early exit); the trajectory is then computed anyway."""
        layout = self._layout(emb, cache)
        b, n_prefix, n_suffix = emb.suffix.shape[0], emb.prefix.shape[1], emb.suffix.shape[1]
        layer = self.n_layers - 1 if layer is None else layer
        if not 0 <= layer < self.n_layers:
            raise ValueError(f"layer {layer} outside 0..{self.n_layers - 1}")
        if any(p.dim() != 3 for p in prompts or []):
            raise ValueError("the Qwen-VL adapter takes input prompts (B, r, d) only: deep prompts (one set of rows per "
                             "block, Capability.DEEP_PROMPTS) are the reference planner's")
        prompts = [p.expand(b, -1, -1) if p.shape[0] == 1 else p for p in (prompts or [])]
        for i in (*masked_prompts, *dropped_prompts):
            if not 0 <= i < len(prompts):
                raise ValueError(f"prompt index {i} outside the {len(prompts)} prompts given")

        # 1. positions of the full sequence (every prompt's placeholders present), then the kept columns
        n_slot = sum(p.shape[1] for p in prompts)
        full_ids = torch.cat([layout.prefix_ids, self._placeholders(b, n_slot), emb.suffix_ids], dim=1)
        full_types = torch.cat([layout.visual_mask.int(), torch.zeros_like(full_ids[:, n_prefix:], dtype=torch.int)],
                               dim=1)
        positions, _ = self.vlm.get_rope_index(full_ids, full_types,
                                               image_grid_thw=layout.image_grid_thw.flatten(0, 1))
        keep = [torch.arange(n_prefix)]
        kept_prompts, masked_cols = [], []
        start, kept = n_prefix, n_prefix  # columns in the full / kept sequence
        for i, p in enumerate(prompts):
            r = p.shape[1]
            if i not in dropped_prompts:
                keep.append(torch.arange(start, start + r))
                kept_prompts.append(p)
                if i in masked_prompts:
                    masked_cols.append((kept, kept + r))
                kept += r
            start += r
        keep.append(torch.arange(start, start + n_suffix))
        positions = positions[:, :, torch.cat(keep).to(positions.device)]

        # 2. rows after the prefix: placeholders + suffix, embedded by the model, placeholders replaced by prompts
        n_kept = kept - n_prefix
        after_ids = torch.cat([self._placeholders(b, n_kept), emb.suffix_ids], dim=1)
        after = torch.cat([self.language_model.embed_tokens(after_ids[:, :n_kept]), emb.suffix], dim=1)
        after = self._splice_prompts(after, after_ids, kept_prompts)

        # 3. the language model, over the whole sequence or only the rows after a cached prefix
        first = 0 if cache is None else n_prefix  # sequence index of the first computed row
        rows = after if cache is not None else torch.cat([emb.prefix, after], dim=1)
        kwargs = {} if cache is not None else self._deepstack_kwargs(layout, extra_rows=after.shape[1])
        past = None if cache is None else DynamicCache(ddp_cache_data=cache.kv,
                                                       config=self.vlm.config.get_text_config())
        mask = self._attention_mask(first, kept + n_suffix, masked_cols, rows.dtype, rows.device)
        out = self.language_model(inputs_embeds=rows, position_ids=positions[:, :, first:], attention_mask=mask,
                                  cache=past, use_cache=cache is not None, output_hidden_states=[layer + 1],
                                  tie_last_hidden_states=False, **kwargs)

        # 4. readout, visual pooling and the first kept prompt's rows at block ``layer``; 5. trajectory from the
        # query rows
        hidden = out.hidden_states[layer + 1]
        readout = hidden[:, -n_suffix:].float().mean(dim=1)
        visual = cache.visual[layer] if cache is not None else self._visual_mean(hidden, layout)
        prompt_rows = None
        if prompt_readout and kept_prompts:
            first_row = n_prefix - first  # the first kept prompt starts right after the prefix
            prompt_rows = hidden[:, first_row:first_row + kept_prompts[0].shape[1]].float().mean(dim=1)
        trajectory = self._decode(out.last_hidden_state[:, -emb.n_queries:])
        return BackboneOutput(trajectory=trajectory.float() + emb.base, readout=readout, visual=visual,
                              prompt_readout=prompt_rows)

    def _decode(self, query_rows: torch.Tensor) -> torch.Tensor:
        weight = next(self.decoder.parameters())
        trajectory = self.decoder(query_rows.to(weight.dtype))
        if trajectory.shape[1:] != (8, 3):
            raise ValueError(f"the trajectory decoder must return (B, 8, 3), got {tuple(trajectory.shape)}")
        return trajectory

    @torch.no_grad()
    def query_rows(self, emb: QwenVLEmbedded, cache: QwenVLPrefixCache | None = None) -> torch.Tensor:
        """(B, n_queries, d) the final (normed) hidden states of the query rows with no prompt: what the decoder
        reads, so a decoder trains on them without running the frozen VLM again."""
        layout = self._layout(emb, cache)
        n_prefix, n_suffix = emb.prefix.shape[1], emb.suffix.shape[1]
        ids = torch.cat([layout.prefix_ids, emb.suffix_ids], dim=1)
        types = torch.cat([layout.visual_mask.int(), torch.zeros_like(emb.suffix_ids, dtype=torch.int)], dim=1)
        positions, _ = self.vlm.get_rope_index(ids, types, image_grid_thw=layout.image_grid_thw.flatten(0, 1))
        rows = emb.suffix if cache is not None else torch.cat([emb.prefix, emb.suffix], dim=1)
        first = n_prefix if cache is not None else 0
        past = None if cache is None else DynamicCache(ddp_cache_data=cache.kv,
                                                       config=self.vlm.config.get_text_config())
        kwargs = {} if cache is not None else self._deepstack_kwargs(layout, extra_rows=n_suffix)
        out = self.language_model(inputs_embeds=rows, position_ids=positions[:, :, first:], cache=past,
                                  use_cache=cache is not None, **kwargs)
        return out.last_hidden_state[:, -emb.n_queries:]

    def forward(self, batch: dict[str, torch.Tensor], prompts: list[torch.Tensor] | None = None,
                layer: int | None = None, masked_prompts: tuple[int, ...] = ()) -> BackboneOutput:
        return self.run(self.embed(batch), prompts, layer, masked_prompts)

    def notice(self, batch: dict[str, torch.Tensor], words: list[str]) -> dict[str, torch.Tensor]:
        """Insert the notice text as real tokens at the end of the instruction, just before the query rows."""
        if self.tokenizer is None:
            raise ValueError("notice needs a tokenizer: pass tokenizer= (text -> ids) to the backbone")
        ids = batch["input_ids"].long()
        _, n_queries = self._check_template(ids)
        text = self.notice_template.format(words=" ".join(w.replace("_", " ") for w in words))
        inserted = torch.tensor(self.tokenizer(text), dtype=torch.long, device=ids.device).expand(ids.shape[0], -1)
        reserved = torch.tensor([self.tokens.slot, self.tokens.query, self.image_token_id, self.video_token_id],
                                device=ids.device)
        if bool(torch.isin(inserted, reserved).any()):
            raise ValueError(f"the notice {text!r} tokenises to a reserved id")
        cut = ids.shape[1] - n_queries
        out = {**batch, "input_ids": torch.cat([ids[:, :cut], inserted, ids[:, cut:]], dim=1)}
        # keep the processor's per-token extras (if the batch carries them) aligned with the new ids
        for key, fill in (("attention_mask", 1), ("mm_token_type_ids", 0)):
            if key in batch:
                x = batch[key]
                out[key] = torch.cat([x[:, :cut], torch.full_like(inserted, fill, dtype=x.dtype), x[:, cut:]], dim=1)
        return out

    # ------------------------------------------------------------ internals
    def _check_template(self, ids: torch.Tensor) -> tuple[int, int]:
        """The prompt slot's column and the number of trailing query tokens; ValueError on anything else."""
        if ids.dim() != 2:
            raise ValueError(f"input_ids must be (B, T), got {tuple(ids.shape)}")
        slot_hits = ids == self.tokens.slot
        counts = slot_hits.sum(dim=1)
        if not bool((counts == 1).all()):
            raise ValueError(f"every row of input_ids needs exactly one prompt-slot token (id {self.tokens.slot}); "
                             f"counts per row: {counts.tolist()}")
        cols = slot_hits.int().argmax(dim=1)
        if not bool((cols == cols[0]).all()):
            raise ValueError(f"the prompt slot must sit at one column in every row, found columns {cols.tolist()}")
        slot_col = int(cols[0])
        if bool((ids[:, slot_col:] == self.image_token_id).any()) or bool((ids == self.video_token_id).any()):
            raise ValueError("image tokens must all come before the prompt slot, and videos are not supported")
        is_query = (ids == self.tokens.query).int()
        n_queries = int(is_query.flip(1).cumprod(dim=1).sum(dim=1).min())  # trailing run of query tokens
        if n_queries == 0 or not bool((is_query.sum(dim=1) == n_queries).all()):
            raise ValueError(f"every row must end with the same run of query tokens (id {self.tokens.query}), and "
                             "hold none elsewhere")
        if n_queries > ids.shape[1] - slot_col - 1:
            raise ValueError("the query tokens must come after the prompt slot")
        return slot_col, n_queries

    def _layout(self, emb: Embedded, cache: QwenVLPrefixCache | None) -> FrameLayout:
        if not isinstance(emb, QwenVLEmbedded):
            raise ValueError("QwenVLBackbone needs the QwenVLEmbedded from its own embed() (select frames with "
                             "emb.select(idx), which keeps the token ids), not a plain Embedded")
        frames, rows = emb.prefix.shape[:2]
        if cache is not None and (cache.length != rows or cache.kv[0][0].shape[0] != frames):
            raise ValueError(f"the cache holds {cache.kv[0][0].shape[0]} frames x {cache.length} prefix rows, the "
                             f"batch {emb.prefix.shape[0]} x {emb.prefix.shape[1]}: not the same frames")
        return emb.layout

    def _placeholders(self, b: int, n: int) -> torch.Tensor:
        device = self.language_model.embed_tokens.weight.device
        return torch.full((b, n), self.tokens.slot, dtype=torch.long, device=device)

    def _splice_prompts(self, rows: torch.Tensor, row_ids: torch.Tensor, prompts: list[torch.Tensor]) -> torch.Tensor:
        """Replace the placeholder rows, in order, by the prompt rows (gradients flow into the prompts)."""
        is_placeholder = row_ids == self.tokens.slot
        if not prompts:
            return rows
        source = torch.cat(prompts, dim=1).to(rows.device, rows.dtype)  # (B, R, d)
        if int(is_placeholder.sum()) != source.shape[0] * source.shape[1]:
            raise ValueError("placeholder rows and prompt rows differ in number")
        return rows.masked_scatter(is_placeholder[..., None], source)

    def _attention_mask(self, first: int, total: int, masked_cols: list[tuple[int, int]], dtype: torch.dtype,
                        device: torch.device) -> torch.Tensor | None:
        """Causal additive (1, 1, rows, total) mask with the masked prompts' columns closed; None = plain causal,
        which the model builds itself. Each masked row still sees itself, so no softmax row is empty; exp of the
        dtype's minimum underflows to exactly 0, which is what makes masking equal dropping."""
        if not masked_cols:
            return None
        allowed = torch.ones(total, total, dtype=torch.bool, device=device).tril()[first:]
        for c0, c1 in masked_cols:
            allowed[:, c0:c1] = False
            idx = torch.arange(c0, c1, device=device)
            allowed[idx - first, idx] = True
        mask = torch.zeros(allowed.shape, dtype=dtype, device=device).masked_fill(~allowed, torch.finfo(dtype).min)
        return mask[None, None]

    def _deepstack_kwargs(self, layout: FrameLayout, extra_rows: int) -> dict:
        if not self.has_deepstack:
            return {}
        b = layout.visual_mask.shape[0]
        visual_pos = torch.cat([layout.visual_mask, layout.visual_mask.new_zeros(b, extra_rows)], dim=1)
        return {"visual_pos_masks": visual_pos,
                "deepstack_visual_embeds": [f.flatten(0, 1) for f in layout.deepstack]}

    @staticmethod
    def _visual_mean(hidden: torch.Tensor, layout: FrameLayout) -> torch.Tensor:
        """(B, d) fp32 mean over the image-token rows of the prefix."""
        m = layout.visual_mask.to(hidden.device)
        p = m.shape[1]
        h = hidden[:, :p].float() * m[..., None]
        return h.sum(dim=1) / m.sum(dim=1, keepdim=True).clamp(min=1)
