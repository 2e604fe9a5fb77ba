"""The reference planner: a small VLA-shaped transformer over four cameras.

Patch embeddings of CAM_F0 (full size) and CAM_L0/R0/B0 (half size) form the
visual rows after one learned system row; a causal transformer with rotary
positions (so inserted rows need no position table) reads them, the prompt
slot, and the suffix; 8 trajectory queries at the end feed a head that
predicts the residual of an (8, 3) trajectory over constant velocity.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from clap.planner.backbone import AttentionUpdate, BackboneOutput, Capability, Embedded
from clap.planner.data import N_HINTS, SCENE_WORDS, CameraSizes, PlannerData


@dataclass(frozen=True, slots=True)
class PlannerConfig:
    d_model: int = 64
    n_layers: int = 3
    n_heads: int = 4
    mlp_ratio: int = 4
    front_hw: tuple[int, int] = (64, 128)
    side_hw: tuple[int, int] = (32, 64)
    patch: int = 16
    filler_vocab: int = 256  # "text" tokens whose embeddings fill the prompt slot in pretraining
    max_filler: int = 16
    n_queries: int = 8

    def __post_init__(self) -> None:
        if self.d_model % self.n_heads or (self.d_model // self.n_heads) % 2:
            raise ValueError("d_model / n_heads must be an even integer (rotary pairs)")
        for h, w in (self.front_hw, self.side_hw):
            if h % self.patch or w % self.patch:
                raise ValueError(f"image size {h}x{w} must be a multiple of the patch size {self.patch}")

    @property
    def cameras(self) -> CameraSizes:
        return CameraSizes(self.front_hw, self.side_hw)

    @property
    def n_visual(self) -> int:
        (fh, fw), (sh, sw), p = self.front_hw, self.side_hw, self.patch
        return (fh // p) * (fw // p) + 3 * (sh // p) * (sw // p)

    def to_dict(self) -> dict:
        return asdict(self)


def rotary_tables(pos: torch.Tensor, head_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """cos and sin, each (T, head_dim / 2), for float positions ``pos`` (T,): computed once per forward and
    shared by every block (they depend on positions only)."""
    inv = 1.0 / (10000 ** (torch.arange(0, head_dim, 2, dtype=torch.float32) / head_dim))
    ang = pos[:, None].float() * inv[None, :]
    return ang.cos(), ang.sin()


def _rotate(x: torch.Tensor, tables: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Rotary embedding of x: (B, H, T, hd) with the tables of its T positions."""
    cos, sin = tables
    x1, x2 = x[..., 0::2], x[..., 1::2]
    out = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
    return out.flatten(-2)


# PyTorch's CPU attention kernel takes the query rows in blocks of 32 while there are fewer than 192 (larger blocks
# above), and its backward sums the key and value gradients block by block. Rows dropped from the front in whole
# blocks leave every remaining block, and so every sum, as it was: the trimmed forward and its gradients with respect
# to the inputs (the prompts) are bitwise those of the full one (tests/planner/test_trimmed_rows.py checks it on the
# shapes training uses).
_QUERY_BLOCK, _QUERY_BLOCKS_GROW_AT = 32, 192


def _trim_start(first_needed: int, rows: int) -> int:
    """The first row a block computes when only rows ``first_needed`` on are read: that row rounded down to a
    whole query block of the attention kernel (0 where its blocks are larger, which is never trimmed)."""
    if rows >= _QUERY_BLOCKS_GROW_AT:
        return 0
    return first_needed // _QUERY_BLOCK * _QUERY_BLOCK


class Block(nn.Module):
    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.n_heads = cfg.n_heads
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, cfg.mlp_ratio * d), nn.GELU(), nn.Linear(cfg.mlp_ratio * d, d))

    def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor], mask: torch.Tensor,
                past: tuple[torch.Tensor, torch.Tensor] | None = None,
                delta: tuple[torch.Tensor, torch.Tensor] | None = None,
                rows_from: int = 0) -> tuple[torch.Tensor, tuple]:
        """x: (B, T, d) rows with rotary tables ``rope`` of their positions; ``past``: cached (k, v) of earlier rows, each
        (B or 1, H, P, hd); mask: (T, P + T) bool, True = may attend; ``delta``: additive updates of the qkv and proj
        weights (a low-rank adapter's), the frozen weights untouched. ``rows_from``: the output rows start at row
        ``rows_from`` of x (every row's keys and values are still computed: the later rows attend to them).
        Returns the output rows and the (k, v) of all of x."""
        b, t, d = x.shape
        qkv_w, proj_w = (self.qkv.weight, self.proj.weight) if delta is None else \
            (self.qkv.weight + delta[0], self.proj.weight + delta[1])
        q, k, v = F.linear(self.ln1(x), qkv_w, self.qkv.bias).view(b, t, 3, self.n_heads, d // self.n_heads) \
            .permute(2, 0, 3, 1, 4)
        cos, sin = rope
        q, k = _rotate(q[:, :, rows_from:], (cos[rows_from:], sin[rows_from:])), _rotate(k, rope)
        keys, values = k, v
        if past is not None:
            keys = torch.cat([past[0].expand(b, -1, -1, -1), k], dim=2)
            values = torch.cat([past[1].expand(b, -1, -1, -1), v], dim=2)
        att = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask[rows_from:])
        x = x[:, rows_from:] + F.linear(att.transpose(1, 2).reshape(b, t - rows_from, d), proj_w, self.proj.bias)
        return x + self.mlp(self.ln2(x)), (k, v)


@dataclass(frozen=True)
class PrefixCache:
    """Keys and values of the prefix rows at every block, and their pooled visual rows.

    The prefix comes before every prompt, so under causal attention none of this
    depends on the prompts: it is computed once per frame and reused by every
    optimisation step and every prompt configuration.
    """

    kv: tuple[tuple[torch.Tensor, torch.Tensor], ...]  # per block: (B, H, P, hd) each
    visual: tuple[torch.Tensor, ...]  # per block: (B, d) mean over the visual rows
    length: int  # P

    def select(self, idx: torch.Tensor) -> "PrefixCache":
        return PrefixCache(tuple((k[idx], v[idx]) for k, v in self.kv), tuple(v[idx] for v in self.visual), self.length)


class ReferencePlanner(nn.Module):
    """Implements ``clap.planner.backbone.Backbone``, with every capability."""

    kind = "reference"
    # positions are row indices (rotary), so rows appended to a cached prefix keep theirs
    capabilities = frozenset(Capability)

    def __init__(self, cfg: PlannerConfig = PlannerConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        d, p = cfg.d_model, cfg.patch
        self.d_model, self.n_layers = d, cfg.n_layers
        self.patch_front = nn.Conv2d(3, d, p, p)
        self.patch_side = nn.Conv2d(3, d, p, p)
        self.camera = nn.Parameter(torch.randn(4, d) * 0.02)
        fh, fw = cfg.front_hw[0] // p, cfg.front_hw[1] // p
        sh, sw = cfg.side_hw[0] // p, cfg.side_hw[1] // p
        self.pos_front = nn.Parameter(torch.randn(fh * fw, d) * 0.02)
        self.pos_side = nn.Parameter(torch.randn(sh * sw, d) * 0.02)
        self.system = nn.Parameter(torch.randn(1, d) * 0.02)
        self.command = nn.Embedding(4, d)
        self.ego = nn.Linear(4, d)
        self.history = nn.Linear(3, d)
        self.history_index = nn.Parameter(torch.randn(4, d) * 0.02)
        self.hint = nn.Embedding(len(SCENE_WORDS), d)
        self.filler = nn.Embedding(cfg.filler_vocab, d)
        self.queries = nn.Parameter(torch.randn(cfg.n_queries, d) * 0.02)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, 3)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    # ------------------------------------------------------------ Backbone
    @property
    def cameras(self) -> CameraSizes:
        return self.cfg.cameras

    def inputs(self, data: PlannerData, idx, notice: list[list[str]] | None = None) -> dict[str, torch.Tensor]:
        """``data.batch(idx)``; with ``notice``, each frame's words as its hint tokens (see ``notice``)."""
        batch = data.batch(idx)
        if notice is not None:
            batch["hints"] = torch.stack([self._hint_row(words, batch["hints"][0]) for words in notice])
        return batch

    def weights_hash(self) -> str:
        h = hashlib.sha256()
        for name, tensor in sorted(self.state_dict().items()):
            h.update(name.encode())
            h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()[:16]

    def embed(self, batch: dict[str, torch.Tensor]) -> Embedded:
        front = batch["front"].float() / 255.0 - 0.5  # (B, 3, H, W)
        side = batch["side"].float() / 255.0 - 0.5  # (B, 3 cams, 3, h, w)
        b = front.shape[0]
        f = self.patch_front(front).flatten(2).transpose(1, 2) + self.pos_front + self.camera[0]
        s = self.patch_side(side.flatten(0, 1)).flatten(2).transpose(1, 2)  # (B*3, n, d)
        s = (s + self.pos_side).view(b, 3, -1, self.d_model) + self.camera[1:, None, :]
        prefix = torch.cat([self.system.expand(b, 1, -1), f, s.flatten(1, 2)], dim=1)
        ego = batch["ego"].float()  # (B, 4) vx, vy, ax, ay
        ego_scaled = ego / torch.tensor([10.0, 2.0, 3.0, 3.0])
        hist = batch["history"].float() / torch.tensor([10.0, 2.0, 0.5])
        suffix = torch.cat([
            self.command(batch["command"].long())[:, None, :],
            self.ego(ego_scaled)[:, None, :],
            self.history(hist) + self.history_index,
            self.hint(batch["hints"].long()),
            self.queries.expand(b, -1, -1),
        ], dim=1)
        return Embedded(prefix=prefix, suffix=suffix, n_queries=self.cfg.n_queries,
                        base=constant_velocity_prior(ego))

    def cache_prefix(self, emb: Embedded, adapter: AttentionUpdate | None = None) -> PrefixCache:
        """See ``Backbone.cache_prefix``; with ``adapter``, the prefix rows under its update (the cache then holds
        for that adapter only)."""
        self._check_adapter(adapter)
        x = emb.prefix
        p = x.shape[1]
        rope = rotary_tables(torch.arange(p, dtype=torch.float32), self.d_model // self.cfg.n_heads)
        mask = torch.ones(p, p, dtype=torch.bool).tril()
        kv, visual = [], []
        for k, block in enumerate(self.blocks):
            x, cache = block(x, rope, mask, delta=None if adapter is None else adapter.deltas(k))
            kv.append(cache)
            visual.append(x[:, 1:].float().mean(dim=1))
        return PrefixCache(tuple(kv), tuple(visual), p)

    def status_rows(self, emb: Embedded) -> torch.Tensor:
        """See ``Backbone.status_rows``: the suffix's ego-status row and its four history rows (after the command)."""
        return emb.suffix[:, 1:2 + self.history_index.shape[0]].float()

    def camera_means(self, emb: Embedded, front_columns: int = 0) -> torch.Tensor:
        """See ``Backbone.camera_means``: the prefix holds the system row, CAM_F0's patches row-major, then the
        three side cameras' patches."""
        (fh, fw), p, d = self.cfg.front_hw, self.cfg.patch, self.d_model
        rows, cols = fh // p, fw // p
        b = emb.prefix.shape[0]
        front = emb.prefix[:, 1:1 + rows * cols].float()
        side = emb.prefix[:, 1 + rows * cols:].float().reshape(b, 3, -1, d)
        groups = [front.mean(dim=1), *side.mean(dim=2).unbind(dim=1)]
        if front_columns:
            grid = front.reshape(b, rows, cols, d)
            groups += [c.mean(dim=(1, 2)) for c in grid.tensor_split(front_columns, dim=2)]
        return torch.stack(groups, dim=1)

    def run(self, emb: Embedded, prompts: list[torch.Tensor] | None = None, layer: int | None = None,
            masked_prompts: tuple[int, ...] = (), dropped_prompts: tuple[int, ...] = (),
            cache: PrefixCache | None = None, readout_only: bool = False,
            adapter: AttentionUpdate | None = None, prompt_readout: bool = False) -> BackboneOutput:
        """See ``Backbone.run``; ``adapter`` as in ``cache_prefix`` (a ``cache`` must come from the same adapter).
        ``dropped_prompts`` leaves prompts out of the sequence but keeps
        every other row's position id, which must equal masking them (tests/planner/test_planner.py).
        With ``cache`` (from ``cache_prefix`` of the same frames) only the rows after the
        prefix are computed; the result equals the full forward (tests/planner/test_prefix_cache.py)."""
        self._check_adapter(adapter)
        b = emb.suffix.shape[0]
        n_prefix = emb.prefix.shape[1] if cache is None else cache.length
        prompts = [p.expand(b, *p.shape[1:]) if p.shape[0] == 1 else p for p in (prompts or [])]
        parts, positions, masked_cols = [], [], []
        deep = []  # (first column, last column + 1, (B, n_layers, r, d)) of every kept deep prompt
        start = kept = n_prefix
        first_prompt = None  # sequence columns of the first prompt kept in the sequence
        for i, p in enumerate(prompts):
            if p.dim() == 4 and p.shape[1] != self.n_layers:
                raise ValueError(f"a deep prompt needs one set of rows per block ({self.n_layers}), got {p.shape[1]}")
            r = p.shape[-2]
            if i not in dropped_prompts:
                if first_prompt is None:
                    first_prompt = (kept, kept + r)
                if p.dim() == 4:  # deep prompt: its own rows at the input of every block (prefix tuning)
                    deep.append((kept, kept + r, p))
                    p = p[:, 0]
                parts.append(p)
                positions.append(torch.arange(start, start + r))
                if i in masked_prompts:
                    masked_cols.append((kept, kept + r))
                kept += r
            start += r
        parts.append(emb.suffix)
        positions.append(torch.arange(start, start + emb.suffix.shape[1]))
        layer = self.n_layers - 1 if layer is None else layer
        if not 0 <= layer < self.n_layers:
            raise ValueError(f"layer {layer} outside 0..{self.n_layers - 1}")
        if cache is None:  # the reference path: one pass over the whole sequence
            parts.insert(0, emb.prefix)
            positions.insert(0, torch.arange(n_prefix))
        x = torch.cat(parts, dim=1)
        rope = rotary_tables(torch.cat(positions).float(), self.d_model // self.cfg.n_heads)
        t_new = x.shape[1]
        first = 0 if cache is None else n_prefix  # sequence index of x's first row
        total = first + t_new
        mask = torch.ones(total, total, dtype=torch.bool).tril()[first:]
        for c0, c1 in masked_cols:
            mask[:, c0:c1] = False
            idx = torch.arange(c0, c1)
            mask[idx - first, idx] = True  # each masked row still sees itself, so no softmax row is empty
        n_suffix = emb.suffix.shape[1]
        read_prompt = prompt_readout and first_prompt is not None
        last = layer if readout_only else self.n_layers - 1
        # The last block computed outputs only the rows read from it (every row's keys and values still enter its
        # attention): the suffix at the readout block, the visual rows there on the uncached path, the first
        # prompt's rows when asked for, the queries at the final block. Stage 1 reads block `layer` from the suffix
        # alone: the prompt rows' own outputs there are never used.
        needed = [t_new - emb.n_queries] if last == self.n_layers - 1 else []
        if last == layer:
            needed += [t_new - n_suffix, *([0] if cache is None else []),
                       *([first_prompt[0] - first] if read_prompt else [])]
        # Only where no weight trains: a weight's gradient sums over every row of the batch, and rows trimmed away
        # regroup that sum (pretraining, fine-tuning and an adapter are not trimmed; prompts and predictions are)
        trim = adapter is None and not (torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters()))
        readout = visual = prompt_rows = None
        for k, block in enumerate(self.blocks):
            for c0, c1, p in deep if k else ():  # the rows block k - 1 wrote there are replaced by the prompt's own
                x = torch.cat([x[:, :c0 - first], p[:, k], x[:, c1 - first:]], dim=1)
            rows_from = _trim_start(min(needed), x.shape[1]) if trim and k == last else 0
            x, _ = block(x, rope, mask, None if cache is None else cache.kv[k],
                         None if adapter is None else adapter.deltas(k), rows_from=rows_from)
            if k == layer:  # x's rows from rows_from on; the suffix is its last n_suffix rows
                readout = x[:, x.shape[1] - n_suffix:].float().mean(dim=1)
                visual = x[:, 1:n_prefix].float().mean(dim=1) if cache is None else cache.visual[k]
                if read_prompt:
                    prompt_rows = x[:, first_prompt[0] - first - rows_from:first_prompt[1] - first - rows_from] \
                        .float().mean(dim=1)
                if readout_only:  # the later blocks cannot change this layer's rows
                    return BackboneOutput(trajectory=None, readout=readout, visual=visual, prompt_readout=prompt_rows)
        q = self.norm(x[:, x.shape[1] - emb.n_queries:])
        # the head predicts a scaled residual over constant velocity
        trajectory = self.head(q) * torch.tensor([4.0, 2.0, 0.3]) + emb.base
        return BackboneOutput(trajectory=trajectory, readout=readout, visual=visual, prompt_readout=prompt_rows)

    def _check_adapter(self, adapter: AttentionUpdate | None) -> None:
        if adapter is not None and adapter.n_blocks != self.n_layers:
            raise ValueError(f"the adapter updates {adapter.n_blocks} blocks; this planner has {self.n_layers}")

    def forward(self, batch: dict[str, torch.Tensor], prompts: list[torch.Tensor] | None = None,
                layer: int | None = None, masked_prompts: tuple[int, ...] = ()) -> BackboneOutput:
        return self.run(self.embed(batch), prompts, layer, masked_prompts)

    def notice(self, batch: dict[str, torch.Tensor], words: list[str]) -> dict[str, torch.Tensor]:
        """Hint tokens for the words of the hint vocabulary (SCENE_WORDS); other words have no token here."""
        row = self._hint_row(words, batch["hints"][0])
        return {**batch, "hints": row.expand_as(batch["hints"]).clone()}

    @staticmethod
    def _hint_row(words: list[str], like: torch.Tensor) -> torch.Tensor:
        """(N_HINTS,) the hint ids of ``words`` that have a token, id 0 ("none") in the rows left over."""
        ids = [SCENE_WORDS.index(w) for w in words if w in SCENE_WORDS and w != "none"][:N_HINTS]
        row = torch.zeros_like(like)
        row[: len(ids)] = torch.tensor(ids, dtype=like.dtype)
        return row

    def filler_rows(self, n: int, batch: int, generator: torch.Generator) -> torch.Tensor:
        """(batch, n, d) embeddings of random filler tokens: text-like rows for the prompt slot."""
        ids = torch.randint(0, self.cfg.filler_vocab, (batch, n), generator=generator)
        return self.filler(ids)


def constant_velocity_prior(ego: torch.Tensor) -> torch.Tensor:
    """(B, 8, 3) straight-ahead trajectory at the current forward speed."""
    steps = 0.5 * torch.arange(1, 9, dtype=torch.float32)
    out = torch.zeros(ego.shape[0], 8, 3)
    out[..., 0] = ego[:, :1].float().abs() * steps
    return out


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

