"""The embedded vision-language planner: plain PyTorch, learns MemTable from scratch on a CPU.

Architecture (``TinyConfig``):

* a shared convolutional frame encoder: 64x64 RGB -> an 8x8 grid of ``d_model`` patch tokens, plus a learned
  2-D position embedding (so coordinates can be read off the grid);
* frame embeddings for role (keyframe buffer vs recent window), 1-indexed position in its list (what
  ``keyframe_positions`` refers to), and recency (0 = the current frame);
* a pre-LN autoregressive text decoder (causal self-attention, cross-attention to every patch token of every
  frame shown, MLP) over the compact :class:`~robosteer.planners.tokenizer.Tokenizer`.

It implements the whole planner interface: batched ``generate`` (greedy or sampled with temperature; per-token
log-probabilities), ``logprobs`` with gradient for the RL losses, ``save``/``load`` (safetensors + JSON) and a
frozen ``reference`` copy.
"""

from __future__ import annotations

import copy
import hashlib
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robosteer.errors import RobosteerError
from robosteer.planners.base import (Completion, Planner, PlannerRequest, read_planner_config, register_planner,
                                     write_planner_config)
from robosteer.planners.grammar import OutputGrammar
from robosteer.planners.prompt import downsample
from robosteer.planners.scoring import TeacherForced
from robosteer.planners.tiny_config import TinyConfig
from robosteer.planners.tokenizer import EOS, PAD, Tokenizer

MAX_WINDOW = 8
MAX_KEYFRAMES = 8


def _fourier(grid: int, bands: int = 6) -> Tensor:
    """[grid*grid, 4*bands] sin/cos features of each cell centre's (y, x) in [-1, 1]."""
    c = (torch.arange(grid, dtype=torch.float32) + 0.5) / grid * 2 - 1
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    freqs = (2.0 ** torch.arange(bands, dtype=torch.float32)) * math.pi / 2
    ang = torch.stack([yy.flatten(), xx.flatten()], -1)[..., None] * freqs  # [G*G, 2, bands]
    return torch.cat([ang.sin(), ang.cos()], -1).flatten(1)


class FrameEncoder(nn.Module):
    """float [N, 3, 64, 64] -> [N, 64, d] patch tokens on an 8x8 grid.

    Two coordinate channels are appended to the pixels (CoordConv) so features can carry where an object sits
    inside its cell, and every token gets a learned projection of Fourier features of its cell centre: the
    decoder reads positions off smooth, precise features instead of learning 64 arbitrary embeddings.
    """

    def __init__(self, cfg: TinyConfig):
        super().__init__()
        if cfg.image_size != 64:
            raise ValueError("the tiny frame encoder is built for 64x64 input")
        d = cfg.d_model
        self.net = nn.Sequential(
            nn.Conv2d(5, 32, 4, stride=4), nn.GELU(),  # 16x16
            nn.Conv2d(32, 64, 3, padding=1), nn.GELU(),
            nn.Conv2d(64, d, 2, stride=2),  # 8x8
        )
        c = torch.linspace(-1, 1, cfg.image_size)
        yy, xx = torch.meshgrid(c, c, indexing="ij")
        self.register_buffer("coords", torch.stack([yy, xx])[None], persistent=False)
        self.register_buffer("fourier", _fourier(8), persistent=False)
        self.pos = nn.Linear(self.fourier.shape[1], d)
        self.norm = nn.LayerNorm(d)

    def forward(self, x: Tensor) -> Tensor:
        x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], 1)
        y = self.net(x).flatten(2).transpose(1, 2)  # [N, 64, d]
        return self.norm(y + self.pos(self.fourier))


class TextConditioner(nn.Module):
    """Every patch token attends to the instruction tokens (one multi-head cross-attention, residual).

    This lets the visual features carry instruction-relative facts ("this cube has the first colour the task
    names") that the decoder's queries can then find directly; without it the tiny model located cubes but
    could not bind the named colour (first pick of ButtonUnmaskSwap at chance between the two cubes).
    """

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads = heads
        self.ln_q, self.ln_t = nn.LayerNorm(d), nn.LayerNorm(d)
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, mem: Tensor, text: Tensor, text_mask: Tensor) -> Tensor:
        """mem [B, M, d]; text [B, P, d]; text_mask [B, P] bool."""
        b, m, d = mem.shape
        h = self.heads
        q = self.q(self.ln_q(mem)).view(b, m, h, d // h).transpose(1, 2)
        k, v = self.kv(self.ln_t(text)).chunk(2, dim=-1)
        k = k.view(b, -1, h, d // h).transpose(1, 2)
        v = v.view(b, -1, h, d // h).transpose(1, 2)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=text_mask[:, None, None, :])
        return mem + self.proj(a.transpose(1, 2).reshape(b, m, d))


class TemporalAttention(nn.Module):
    """Divided space-time attention (TimeSformer-style): every grid cell attends across the frames shown at
    the same cell, so a cell's token can carry its history (a cube seen there in a keyframe, a container
    leaving it during a swap). Cheap: attention over F frames per cell."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads = heads
        self.ln = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, x: Tensor, frame_mask: Tensor) -> Tensor:
        """x [B, F, C, d] (C grid cells); frame_mask [B, F] bool."""
        b, f, c, d = x.shape
        h = self.heads
        y = self.ln(x).transpose(1, 2).reshape(b * c, f, d)
        q, k, v = (t.view(b * c, f, h, d // h).transpose(1, 2) for t in self.qkv(y).chunk(3, dim=-1))
        m = frame_mask[:, None, :].expand(b, c, f).reshape(b * c, 1, 1, f)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=m)
        a = self.proj(a.transpose(1, 2).reshape(b, c, f, d)).transpose(1, 2)
        return x + a


class Block(nn.Module):
    def __init__(self, d: int, heads: int, mlp: int):
        super().__init__()
        self.heads = heads
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.xq = nn.Linear(d, d)
        self.xkv = nn.Linear(d, 2 * d)
        self.xproj = nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, mlp * d), nn.GELU(), nn.Linear(mlp * d, d))

    def _split(self, x: Tensor) -> Tensor:
        b, t, d = x.shape
        return x.view(b, t, self.heads, d // self.heads).transpose(1, 2)

    def memory_kv(self, mem: Tensor) -> tuple[Tensor, Tensor]:
        """Cross-attention keys and values [B, h, M, dh], contiguous: every decode step reads all of them, and
        the attention kernel reads a contiguous copy about 1.7x faster than the strided view (same values)."""
        k, v = self.xkv(mem).chunk(2, dim=-1)
        return self._split(k).contiguous(), self._split(v).contiguous()

    def forward(self, x: Tensor, self_mask: Tensor, mem_kv: tuple[Tensor, Tensor], mem_mask: Tensor,
                cache: dict | None = None, share: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """x [B, T, d]; self_mask [B, 1, T, S] bool (True = attend); mem_mask [B, 1, 1, M] bool.

        ``share = (groups, where)``: the memory keys/values and mask hold R distinct memories, not B;
        ``groups`` [R, n] lists the rows that read each (padded by repeating one), ``where`` [B] is each row's
        place in ``groups.flatten()``. The rows of a memory attend to it as one batch of ``n * T`` queries, so
        its keys and values are read once instead of once per row."""
        b, t, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).chunk(3, dim=-1)
        q, k, v = self._split(q), self._split(k), self._split(v)
        if cache is not None:
            if "cap" in cache:  # preallocated for ``cap`` positions: each step writes its slice, nothing is copied
                n = cache.get("n", 0)
                if "k" not in cache:
                    cache["k"] = k.new_empty(b, self.heads, cache["cap"], d // self.heads)
                    cache["v"] = torch.empty_like(cache["k"])
                cache["k"][:, :, n : n + t] = k
                cache["v"][:, :, n : n + t] = v
                cache["n"] = n + t
                k, v = cache["k"][:, :, : n + t], cache["v"][:, :, : n + t]
            else:
                if "k" in cache:
                    k = torch.cat([cache["k"], k], dim=2)
                    v = torch.cat([cache["v"], v], dim=2)
                cache["k"], cache["v"] = k, v
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=self_mask)
        x = x + self.proj(a.transpose(1, 2).reshape(b, t, d))
        xq = self._split(self.xq(self.ln2(x)))  # [B, h, T, dh]
        if share is None:
            a = F.scaled_dot_product_attention(xq, mem_kv[0], mem_kv[1], attn_mask=mem_mask)
        else:
            groups, where = share
            r, n = groups.shape
            h, dh = xq.shape[1], xq.shape[3]
            qg = xq[groups.flatten()].view(r, n, h, t, dh).transpose(1, 2).reshape(r, h, n * t, dh)
            a = F.scaled_dot_product_attention(qg, mem_kv[0], mem_kv[1], attn_mask=mem_mask)
            a = a.view(r, h, n, t, dh).transpose(1, 2).reshape(r * n, h, t, dh)[where]
        x = x + self.xproj(a.transpose(1, 2).reshape(b, t, d))
        return x + self.mlp(self.ln3(x))


class TinyVLM(nn.Module):
    def __init__(self, cfg: TinyConfig, vocab: int):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.encoder = FrameEncoder(cfg)
        self.role = nn.Embedding(2, d)  # 0: keyframe buffer, 1: recent window
        self.slot = nn.Embedding(max(MAX_WINDOW, MAX_KEYFRAMES) + 1, d)  # 1-indexed position in its list
        self.recency = nn.Embedding(MAX_WINDOW + 1, d)  # 0 = current frame (window only)
        self.tok = nn.Embedding(vocab, d)
        self.pos = nn.Embedding(cfg.max_len, d)
        self.cond = TextConditioner(d, cfg.n_heads) if cfg.text_conditioning else None
        self.temporal = TemporalAttention(d, cfg.n_heads) if cfg.temporal_attention else None
        self.blocks = nn.ModuleList(Block(d, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, vocab, bias=False)
        self.apply(self._init)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, (nn.Linear, nn.Conv2d)):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)

    def frame_memory(self, patches: Tensor, role: Tensor, slot: Tensor, recency: Tensor,
                     frame_mask: Tensor) -> Tensor:
        """The part of the memory that sees no text: patches [B, F, 64, d] (the encoder's, per frame) plus
        the frame embeddings, through the temporal attention -> [B, F*64, d]."""
        emb = self.role(role) + self.slot(slot) + self.recency(recency)  # [B, F, d]
        mem = patches + emb[:, :, None, :]
        if self.temporal is not None:
            mem = self.temporal(mem, frame_mask)
        return mem.flatten(1, 2)

    def condition(self, mem: Tensor, prompt: Tensor, prompt_mask: Tensor) -> Tensor:
        """The text conditioning of a frame memory [B, M, d] on its prompt (identity without it)."""
        if self.cond is None:
            return mem
        positions = (prompt_mask.cumsum(1) - 1).clamp(min=0)
        return self.cond(mem, self.tok(prompt) + self.pos(positions), prompt_mask)

    def decode(self, ids: Tensor, positions: Tensor, self_mask: Tensor, mem_kv: list, mem_mask: Tensor,
               caches: list | None = None, hidden: bool = False, share: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """Logits [B, T, V], or the final normed hidden states [B, T, d] when ``hidden``. ``share``: see
        :meth:`Block.forward`."""
        x = self.tok(ids) + self.pos(positions)
        for k, blk in enumerate(self.blocks):
            x = blk(x, self_mask, mem_kv[k], mem_mask, None if caches is None else caches[k], share)
        x = self.ln_f(x)
        return x if hidden else self.head(x)


class _decode_threads:
    """One intra-op thread for the token-by-token loop of a small batch on CPU: its matrices are tiny, and extra
    threads only add wake-up latency. From ``SMALL_BATCH`` rows up the cross-attention over every row's memory
    is large enough to share (2 threads: 1.4-1.5x on 16-128 rows on a 2-core CPU). Restores the setting after."""

    SMALL_BATCH = 4

    def __init__(self, device: torch.device, rows: int = 1):
        self.active = device.type == "cpu" and rows < self.SMALL_BATCH

    def __enter__(self) -> None:
        if self.active:
            self.saved = torch.get_num_threads()
            torch.set_num_threads(1)

    def __exit__(self, *exc: Any) -> None:
        if self.active:
            torch.set_num_threads(self.saved)


def _keep(f: Any, name: str, value: Any) -> None:
    """Store a derived value on a frame object (a bare array cannot hold one: nothing is kept)."""
    if hasattr(f, "image"):
        try:
            setattr(f, name, value)
        except AttributeError:
            pass


def _small_of(f: Any, size: int) -> np.ndarray:
    """A frame pooled to ``size`` px, kept on the frame object (``f._small``) for its next use."""
    small = getattr(f, "_small", None) if hasattr(f, "image") else None
    if small is None or small.shape[0] != size:
        small = downsample(np.asarray(f.image if hasattr(f, "image") else f), size)
        _keep(f, "_small", small)
    return small


def _frame_key(f: Any, size: int) -> bytes:
    """A 16-byte digest of a frame's pooled pixels (equal frames in different objects get equal keys), kept
    on the frame beside the pooled pixels it was computed from."""
    small = _small_of(f, size)
    c = getattr(f, "_tiny_key", None)
    if c is not None and c[0] is small:
        return c[1]
    key = hashlib.blake2b(small.tobytes(), digest_size=16).digest()
    _keep(f, "_tiny_key", (small, key))
    return key


def _normalize(pix: np.ndarray, device: torch.device) -> Tensor:
    """uint8 [N, 64, 64, 3] -> float [N, 3, 64, 64]: each frame minus its background (per-channel median),
    times 4. The table goes to ~0 and the small objects that carry the task stand out, which the
    cross-attention needs to find them early in training."""
    x = torch.from_numpy(pix).to(device).permute(0, 3, 1, 2).float().div_(255.0)
    return (x - x[..., ::2, ::2].flatten(-2).median(-1).values[..., None, None]) * 4.0  # median of every 4th px


@register_planner("tiny")
class TinyPlanner(TeacherForced, Planner):
    """The ``tiny`` backend. ``TinyPlanner(cfg)`` builds fresh weights; ``TinyPlanner.load(dir)`` restores."""

    share_memory = True  # build the frame memory once per distinct request (False: per request; benchmarks)
    cache_frames = True  # reuse frame encodings / frozen frame memories while their weights are unchanged
    fast_decode = True  # _fast_decode_loop, and prompts run once per distinct request (False: the plain path, for
    # benchmarks and agreement tests)

    def __init__(self, cfg: TinyConfig | None = None, **overrides: Any):
        self.cfg = cfg or TinyConfig(**overrides)
        self.tokenizer = Tokenizer()
        torch.manual_seed(self.cfg.seed)
        self.model = TinyVLM(self.cfg, len(self.tokenizer))
        if self.cfg.freeze_encoder:
            for p in self.model.encoder.parameters():
                p.requires_grad_(False)
        self.grammar = OutputGrammar(self.tokenizer)
        self._gen = torch.Generator().manual_seed(self.cfg.seed + 1)
        self.device = torch.device("cpu")
        self._token = object()  # names this planner's weights in the frame caches (see _cache_tag)

    def to(self, device: str | torch.device) -> "TinyPlanner":
        """Move the weights (and every tensor built from now on) to ``device``; returns self."""
        self.device = torch.device(device)
        self.model.to(self.device)
        return self

    # ------------------------------------------------------------------ inputs
    def _cache_tag(self, *modules: nn.Module | None) -> tuple | None:
        """What a tensor computed by ``modules`` stays valid for: this planner, its device and the version of
        every parameter (an optimizer step or a load bumps it). None when it cannot be reused: caching is
        off, or the modules train under autograd right now (their graph is needed)."""
        if not self.cache_frames:
            return None
        params = [q for m in modules if m is not None for q in m.parameters()]
        if torch.is_grad_enabled() and any(q.requires_grad for q in params):
            return None
        return (self._token, str(self.device), tuple(q._version for q in params))

    def _patches(self, frames: list[Any]) -> Tensor:
        """The encoder's patch tokens [N, 64, d] of each frame (None: a blank frame). A frame object keeps
        its encoding while the encoder's weights are unchanged, so a frame shown again in a later call (the
        keyframe buffer, the window that slides by a few frames) or scored by the learner is encoded once."""
        tag = self._cache_tag(self.model.encoder)
        out: list[Tensor | None] = [None] * len(frames)
        todo = []
        for j, f in enumerate(frames):
            c = getattr(f, "_tiny_patch", None) if tag is not None and f is not None else None
            if c is not None and c[0] == tag and c[1] is getattr(f, "_small", None):
                out[j] = c[2]
            else:
                todo.append(j)
        if todo:
            size = self.cfg.image_size
            blank = np.zeros((size, size, 3), np.uint8)
            pix = np.stack([blank if frames[j] is None else _small_of(frames[j], size) for j in todo])
            enc = self.model.encoder(_normalize(pix, self.device))
            for j, e in zip(todo, enc):
                out[j] = e
                if tag is not None and frames[j] is not None:
                    _keep(frames[j], "_tiny_patch", (tag, frames[j]._small, e))
        return torch.stack(out)

    def _layout(self, requests: list[PlannerRequest]) -> dict[str, Any]:
        """Frames shown per request (keyframes, then the window; None pads) and their role / slot / recency
        embeddings' indices and mask, [B, F] each (F: the most frames in the batch, at least 1)."""
        n_f = max(1, max(len(r.keyframes[-MAX_KEYFRAMES:]) + len(r.window[-MAX_WINDOW:]) for r in requests))
        b = len(requests)
        role = np.zeros((b, n_f), np.int64)
        slot = np.zeros((b, n_f), np.int64)
        rec = np.zeros((b, n_f), np.int64)
        mask = np.zeros((b, n_f), bool)
        frames: list[list[Any]] = []
        for i, r in enumerate(requests):
            kf, win = r.keyframes[-MAX_KEYFRAMES:], r.window[-MAX_WINDOW:]
            shown = list(kf) + list(win)
            nk = len(kf)
            role[i, nk : nk + len(win)] = 1
            slot[i, :nk] = np.arange(1, nk + 1)
            slot[i, nk : nk + len(win)] = np.arange(1, len(win) + 1)
            rec[i, nk : nk + len(win)] = np.arange(len(win) - 1, -1, -1)
            mask[i, : len(shown)] = True
            if not shown:
                mask[i, 0] = True  # attend to a blank frame rather than to nothing
            frames.append(shown + [None] * (n_f - len(shown)))
        dev = self.device
        return {"frames": frames, "n": [max(1, sum(f is not None for f in fr)) for fr in frames],
                "role": torch.from_numpy(role).to(dev), "slot": torch.from_numpy(slot).to(dev),
                "recency": torch.from_numpy(rec).to(dev), "frame_mask": torch.from_numpy(mask).to(dev)}

    def _frame_memory(self, requests: list[PlannerRequest]) -> tuple[Tensor, Tensor]:
        """The text-free frame memory [B, F*64, d] and its frame mask [B, F].

        With the whole frame memory frozen (``freeze("memory")``) a request keeps its memory while the
        weights are unchanged, so the learner's recomputation of the rollout's calls skips the encoder and the
        temporal attention (the text conditioning, which reads the trainable token embeddings, still runs)."""
        m = self.model
        parts = (m.encoder, m.role, m.slot, m.recency, m.temporal)
        tag = self._cache_tag(*parts)
        keep = tag is not None and not any(q.requires_grad for p in parts if p is not None for q in p.parameters())
        # (a tag under no_grad with trainable parts serves this call only: the learner will need their graph)
        lay = self._layout(requests)
        n_f = lay["frame_mask"].shape[1]
        todo = [i for i, r in enumerate(requests)
                if tag is None or getattr(r, "_tiny_mem", (None,))[0] != tag]
        if len(todo) == len(requests):
            pre = self._build_frame_memory(lay, todo)
        else:
            pre = torch.zeros(len(requests), n_f * 64, self.cfg.d_model, device=self.device)
            if todo:
                pre[todo] = self._build_frame_memory(lay, todo)
            computed = set(todo)
            for i, r in enumerate(requests):
                if i not in computed:
                    pre[i, : r._tiny_mem[1].shape[0]] = r._tiny_mem[1]
        if keep:
            for i in todo:
                requests[i]._tiny_mem = (tag, pre[i, : lay["n"][i] * 64])
        return pre, lay["frame_mask"]

    def _build_frame_memory(self, lay: dict[str, Any], rows: list[int]) -> Tensor:
        """Frame memory [len(rows), F*64, d] of the layout's ``rows``."""
        frames = [f for i in rows for f in lay["frames"][i]]
        n_f = lay["frame_mask"].shape[1]
        patches = self._patches(frames).view(len(rows), n_f, 64, -1)
        sel = torch.tensor(rows, device=self.device)
        return self.model.frame_memory(patches, lay["role"][sel], lay["slot"][sel], lay["recency"][sel],
                                       lay["frame_mask"][sel])

    def _distinct(self, requests: list[PlannerRequest]) -> tuple[list[int], list[int]]:
        """Requests that show the model the same thing (instruction and frames, compared by the downsampled
        pixels' digests): the first of each kind, and for every request the index of its kind in that list.
        The K episodes of an RL group share a seed, so their first calls are identical."""
        size = self.cfg.image_size
        kind: dict[tuple, int] = {}
        reps, inverse = [], []
        for i, r in enumerate(requests):
            kf, win = r.keyframes[-MAX_KEYFRAMES:], r.window[-MAX_WINDOW:]
            key = (r.instruction, len(kf), *(_frame_key(f, size) for f in list(kf) + list(win)))
            if key not in kind:
                kind[key] = len(reps)
                reps.append(i)
            inverse.append(kind[key])
        return reps, inverse

    def _memory_kv(self, requests: list[PlannerRequest], prompt: Tensor,
                   prompt_mask: Tensor) -> tuple[list, Tensor, tuple[Tensor, Tensor] | None]:
        """Per-block cross-attention keys/values of the frame memory, its mask [R, 1, 1, M] and the ``share``
        layout of :meth:`Block.forward`. The memory is built once per distinct request (R of them) and every
        row reading it attends to that one copy (gradients of its readers add up); ``share`` is None when every
        request is distinct (R = B)."""
        reps, inverse = self._distinct(requests) if self.share_memory else (None, None)
        if reps is None or len(reps) == len(requests):
            kv, mask = self._build_memory_kv(requests, prompt, prompt_mask)
            return kv, mask, None
        sel = torch.tensor(reps, device=self.device)
        kv, mask = self._build_memory_kv([requests[i] for i in reps], prompt[sel], prompt_mask[sel])
        return kv, mask, self._share_layout(inverse, len(reps))

    def _share_layout(self, inverse: list[int], r: int) -> tuple[Tensor, Tensor] | None:
        """The ``share`` layout of :meth:`Block.forward` for rows reading memories ``inverse`` (each row's memory
        index, ``r`` memories); None when every row reads its own memory in row order."""
        if r == len(inverse) and inverse == list(range(r)):
            return None
        members: list[list[int]] = [[] for _ in range(r)]
        place = []  # each row's index among its memory's readers
        for row, kind in enumerate(inverse):
            place.append(len(members[kind]))
            members[kind].append(row)
        n = max(len(m) for m in members)
        groups = torch.tensor([m + [m[0]] * (n - len(m)) for m in members], device=self.device)
        where = torch.tensor([kind * n + j for kind, j in zip(inverse, place)], device=self.device)
        return groups, where

    def _build_memory_kv(self, requests: list[PlannerRequest], prompt: Tensor,
                         prompt_mask: Tensor) -> tuple[list, Tensor]:
        pre, frame_mask = self._frame_memory(requests)
        mem = self.model.condition(pre, prompt, prompt_mask)
        b, f = frame_mask.shape
        mask = frame_mask[:, :, None].expand(b, f, 64).flatten(1)
        kv = [blk.memory_kv(mem) for blk in self.model.blocks]
        return kv, mask[:, None, None, :]

    def _prompts(self, requests: list[PlannerRequest]) -> tuple[Tensor, Tensor]:
        """Left-padded prompt ids [B, P] and their mask."""
        enc = [self.tokenizer.encode_prompt(r.instruction) for r in requests]
        p = max(len(e) for e in enc)
        ids = torch.full((len(enc), p), PAD, dtype=torch.long)
        mask = torch.zeros((len(enc), p), dtype=torch.bool)
        for i, e in enumerate(enc):
            ids[i, p - len(e) :] = torch.tensor(e)
            mask[i, p - len(e) :] = True
        return ids.to(self.device), mask.to(self.device)

    @staticmethod
    def _self_mask(key_mask: Tensor, t_new: int) -> Tensor:
        """Causal mask for the last ``t_new`` positions of a sequence with key padding ``key_mask`` [B, S]."""
        s = key_mask.shape[1]
        causal = torch.ones(s, s, dtype=torch.bool, device=key_mask.device).tril()[s - t_new :]  # [t_new, S]
        return causal[None, None] & key_mask[:, None, None, :]

    # ------------------------------------------------------------------ interface
    @torch.no_grad()
    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0,
                 seeds: list[int] | None = None) -> list[Completion]:
        if not requests:
            return []
        self.check_sampling(sample, temperature)
        was_training = self.model.training
        self.model.eval()
        try:
            return self._generate(requests, sample, temperature, seeds)
        finally:
            self.model.train(was_training)

    def _generate(self, requests, sample, temperature, seeds) -> list[Completion]:
        b = len(requests)
        gens = [torch.Generator().manual_seed(int(s)) for s in seeds] if (sample and seeds is not None) else None
        ids, key_mask = self._prompts(requests)
        mem_kv, mem_mask, share = self._memory_kv(requests, ids, key_mask)
        budget = min(self.cfg.max_new_tokens, self.cfg.max_len - ids.shape[1])
        fast = self.fast_decode
        caches: list[dict] = [{"cap": ids.shape[1] + budget * (1 + self.DRAFT)} if fast else {}
                              for _ in self.model.blocks]
        positions = (key_mask.cumsum(1) - 1).clamp(min=0)
        if fast:
            last = self._prompt_pass(ids, key_mask, positions, mem_kv, mem_mask, caches, share)
        else:
            logits = self.model.decode(ids, positions, self._self_mask(key_mask, ids.shape[1]), mem_kv, mem_mask,
                                       caches, share=share)
            last = logits[:, -1]
        pos = positions[:, -1]
        states = [self.grammar.start() for _ in range(b)] if self.cfg.constrained else None
        loop = self._fast_decode_loop if fast else self._decode_loop
        with _decode_threads(self.device, b):
            return loop(b, ids, key_mask, mem_kv, mem_mask, caches, last, pos, states, budget, sample, temperature,
                        gens, share)

    @staticmethod
    def _readers(share: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        """For a ``share`` layout: the first row reading each memory [R], and each row's memory [B]."""
        groups, where = share
        return groups[:, 0], torch.div(where, groups.shape[1], rounding_mode="floor")

    def _prompt_pass(self, ids: Tensor, key_mask: Tensor, positions: Tensor, mem_kv: list, mem_mask: Tensor,
                     caches: list[dict], share: tuple[Tensor, Tensor] | None) -> Tensor:
        """The prompt through the decoder once per distinct request (rows that share a memory share the prompt
        too: same instruction, same frames), the caches then copied to every row. Returns every row's logits at
        the prompt's last position [B, V] (what predicts the first completion token)."""
        if share is None:
            h = self.model.decode(ids, positions, self._self_mask(key_mask, ids.shape[1]), mem_kv, mem_mask, caches,
                                  hidden=True)
            return self.model.head(h[:, -1])
        reps, kinds = self._readers(share)
        h = self.model.decode(ids[reps], positions[reps], self._self_mask(key_mask[reps], ids.shape[1]), mem_kv,
                              mem_mask, caches, hidden=True)
        for c in caches:
            c["k"], c["v"] = c["k"].index_select(0, kinds), c["v"].index_select(0, kinds)
        return self.model.head(h[:, -1]).index_select(0, kinds)

    def _decode_loop(self, b, ids, key_mask, mem_kv, mem_mask, caches, last, pos, states, budget, sample,
                     temperature, gens, share=None) -> list[Completion]:
        out_ids: list[list[int]] = [[] for _ in range(b)]
        out_lp: list[list[float]] = [[] for _ in range(b)]
        done = torch.zeros(b, dtype=torch.bool, device=self.device)
        for _ in range(budget):
            scaled = last / (temperature if sample else 1.0)
            if states is not None:
                scaled = scaled + self.grammar.mask(states).to(scaled.device)
            logp = F.log_softmax(scaled.float(), dim=-1).cpu()  # sampling stays on the CPU generators
            if not sample:
                nxt = logp.argmax(-1)
            elif gens is not None:
                nxt = torch.stack([torch.multinomial(logp[i].exp(), 1, generator=gens[i])[0] for i in range(b)])
            else:
                nxt = torch.multinomial(logp.exp(), 1, generator=self._gen)[:, 0]
            ended = done.cpu()
            for i in range(b):
                if not ended[i]:
                    out_ids[i].append(int(nxt[i]))
                    out_lp[i].append(float(logp[i, nxt[i]]))
                    if states is not None:
                        states[i] = self.grammar.advance(states[i], int(nxt[i]))
            nxt = nxt.to(self.device)
            done |= nxt == EOS
            if bool(done.all()):
                break
            key_mask = torch.cat([key_mask, torch.ones(b, 1, dtype=torch.bool, device=self.device)], 1)
            pos = pos + 1
            logits = self.model.decode(nxt[:, None], pos[:, None], self._self_mask(key_mask, 1), mem_kv, mem_mask, caches,
                                       share=share)
            last = logits[:, -1]
        return [Completion(self.tokenizer.decode(t), t, lp) for t, lp in zip(out_ids, out_lp)]

    DRAFT = 2  # forced tokens drafted after a row's last one (the grammar's longest forced run)

    def _fast_decode_loop(self, b, ids, key_mask, mem_kv, mem_mask, caches, last, pos, states, budget, sample,
                          temperature, gens, share=None) -> list[Completion]:
        """:meth:`_decode_loop`'s tokens and log-probabilities in fewer, cheaper passes.

        * Jump-forward with a check: after each sampled token the tokens the output grammar forces next (`` at <``
          after the object, ``>", "keyframe_positions": [`` after the last digit, the end after ``]}``) are fed
          in the same pass as drafts. The row samples each position in order from the model's own distribution,
          with its own generator, exactly as one token a pass would; a draft counts only where the sample equals
          it, and the first sample that differs is kept and fed next. An unconstrained model is checked like any
          other: drafts steer nothing, they only let one pass read the memory for several tokens.
        * The self-attention caches are written in place (``caches`` preallocated); a seeded sample draws
          torch.multinomial's own noise (``argmax(p / Exp(1))`` from the row's generator).
        * Once at least half of the rows in the batch have ended they leave it (their caches, and the memories no
          live row reads, are dropped).

        Rows are independent in every layer, so a row's values do not depend on which rows share its batch; an
        unseeded sample (one generator for the batch) runs one token a pass for every row to the end, as the
        plain loop does."""
        g = self.grammar
        out_ids: list[list[int]] = [[] for _ in range(b)]
        out_lp: list[list[float]] = [[] for _ in range(b)]
        live = list(range(b))  # original row of each row in the batch
        ended = [False] * b  # per row in the batch
        gst = [g.start() for _ in range(b)]  # grammar state after each original row's tokens
        inverse = list(range(b)) if share is None else self._readers(share)[1].tolist()  # row -> memory
        exact = not sample or gens is not None  # every row's draws its own: drafts and compaction are safe
        div = temperature if sample else 1.0
        logits = last[:, None]  # [B, L, V]: the distributions of this pass's positions
        drafts: list[list[int]] = [[] for _ in range(b)]  # fed after each row's last token in this pass
        dev = self.device
        while True:
            n, length = len(live), logits.shape[1]
            scaled = logits / div
            if states is not None:  # constrained: each position's mask is that of its grammar state
                rows = []
                for j, i in enumerate(live):
                    st, seq = gst[i], [gst[i]]
                    for t in drafts[j]:
                        st = g.advance(st, t)
                        seq.append(st)
                    rows.append(g.mask(seq + [seq[-1]] * (length - len(seq))))
                scaled = scaled + torch.stack(rows).to(scaled.device)
            logp = F.log_softmax(scaled.float(), dim=-1).cpu()  # sampling stays on the CPU generators
            probs = logp.exp() if sample and gens is not None else None
            going = [j for j in range(n) if not ended[j]]
            feed: list[int] = [EOS] * n  # the token each row feeds next
            accepted = [0] * n
            for k in range(length):
                if not going:
                    break
                if not sample:
                    toks = logp[going, k].argmax(-1).tolist()
                elif gens is not None:
                    noise = torch.empty(len(going), logp.shape[-1])
                    for q, j in enumerate(going):
                        noise[q].exponential_(generator=gens[live[j]])
                    toks = (probs[going, k] / noise).argmax(-1).tolist()
                else:  # one generator for the batch: every row draws, as in the plain loop (no drafts here)
                    every = torch.multinomial(logp[:, 0].exp(), 1, generator=self._gen)[:, 0].tolist()
                    toks = [every[j] for j in going]
                nxt = []
                for q, j in enumerate(going):
                    i, t = live[j], toks[q]
                    out_ids[i].append(t)
                    out_lp[i].append(float(logp[j, k, t]))
                    gst[i] = g.advance(gst[i], t)
                    if t == EOS or len(out_ids[i]) >= budget:
                        ended[j] = True
                    elif k < len(drafts[j]) and t == drafts[j][k]:
                        accepted[j] += 1  # the draft was this sample: the next position's distribution holds
                        nxt.append(j)
                    else:
                        feed[j] = t
                going = nxt
            if all(ended):
                break
            if length > 1:  # drafts that were not sampled leave the cache: nothing attends to them again
                width = key_mask.shape[1]
                for j in range(n):
                    key_mask[j, width - length + 1 + accepted[j] :] = False
            pos = pos + 1 + torch.tensor(accepted, device=dev)  # where each row's next fed token sits
            if exact and 2 * sum(ended) >= n:
                keep = [j for j, e in enumerate(ended) if not e]
                sel = torch.tensor(keep, device=dev)
                live, feed = [live[j] for j in keep], [feed[j] for j in keep]
                ended = [False] * len(keep)
                kinds = sorted({inverse[j] for j in keep})
                if len(kinds) < mem_mask.shape[0]:
                    msel = torch.tensor(kinds, device=dev)
                    mem_kv = [(k_.index_select(0, msel), v_.index_select(0, msel)) for k_, v_ in mem_kv]
                    mem_mask = mem_mask.index_select(0, msel)
                renum = {m: r for r, m in enumerate(kinds)}
                inverse = [renum[inverse[j]] for j in keep]
                share = self._share_layout(inverse, len(kinds))
                for c in caches:
                    c["k"], c["v"] = c["k"].index_select(0, sel), c["v"].index_select(0, sel)
                key_mask, pos = key_mask.index_select(0, sel), pos.index_select(0, sel)
            n = len(live)
            drafts = [g.forced(gst[i], min(self.DRAFT, budget - len(out_ids[i]) - 1)) if exact and not ended[j] else []
                      for j, i in enumerate(live)]
            length = 1 + max(len(d) for d in drafts)
            inp = torch.full((n, length), PAD, dtype=torch.long)
            new_keys = torch.zeros((n, length), dtype=torch.bool)
            for j in range(n):
                seq = [feed[j]] + drafts[j]
                inp[j, : len(seq)] = torch.tensor(seq)
                new_keys[j, : len(seq)] = True
            key_mask = torch.cat([key_mask, new_keys.to(dev)], 1)
            positions = (pos[:, None] + torch.arange(length, device=dev)).clamp(max=self.cfg.max_len - 1)
            logits = self.model.decode(inp.to(dev), positions, self._self_mask(key_mask, length), mem_kv, mem_mask,
                                       caches, share=share)
        return [Completion(self.tokenizer.decode(t), t, lp) for t, lp in zip(out_ids, out_lp)]

    def completion_ids(self, text: str) -> list[int]:
        """Token ids of a target text (teacher forcing), ``EOS`` appended."""
        return self.tokenizer.encode(text) + [EOS]

    def _teacher_forced(self, requests: list[PlannerRequest], seqs: list[list[int]]) -> tuple[Tensor, Tensor]:
        if len(requests) != len(seqs):
            raise ValueError(f"{len(requests)} requests but {len(seqs)} completions")
        ids, pmask = self._prompts(requests)
        mem_kv, mem_mask, share = self._memory_kv(requests, ids, pmask)
        t = max(1, max(len(s) for s in seqs))
        b, p = ids.shape
        if p + t > self.cfg.max_len:
            t = self.cfg.max_len - p
            seqs = [s[:t] for s in seqs]
        comp = torch.full((b, t), PAD, dtype=torch.long)
        cmask = torch.zeros((b, t), dtype=torch.bool)
        for i, s in enumerate(seqs):
            comp[i, : len(s)] = torch.tensor(s[:t], dtype=torch.long)
            cmask[i, : len(s)] = True
        comp, cmask = comp.to(self.device), cmask.to(self.device)
        key_mask = torch.cat([pmask, torch.ones(b, t - 1, dtype=torch.bool, device=self.device)], 1)
        positions = (key_mask.cumsum(1) - 1).clamp(min=0)
        if share is not None and self.fast_decode:
            # rows that share a memory share the prompt: it runs once per distinct request, and each row's
            # completion attends to its request's prompt keys and values (their gradients add up)
            caches: list[dict] = [{} for _ in self.model.blocks]
            first = self._prompt_pass(ids, pmask, positions[:, :p], mem_kv, mem_mask, caches, share)[:, None]
            if t == 1:
                return first, cmask.float()
            rest = self.model.decode(comp[:, :-1], positions[:, p:], self._self_mask(key_mask, t - 1), mem_kv,
                                     mem_mask, caches, share=share)
            return torch.cat([first, rest], 1), cmask.float()
        # inputs: prompt + completion[:-1]; the prediction at prompt end is completion[0]
        full = torch.cat([ids, comp[:, :-1]], 1)
        logits = self.model.decode(full, positions, self._self_mask(key_mask, full.shape[1]), mem_kv, mem_mask,
                                   share=share)
        return logits[:, p - 1 :], cmask.float()

    def features(self, requests: list[PlannerRequest]) -> Tensor:
        """[B, d_model]: the decoder's final hidden state at the last prompt token (what a value head reads)."""
        ids, pmask = self._prompts(requests)
        mem_kv, mem_mask, share = self._memory_kv(requests, ids, pmask)
        positions = (pmask.cumsum(1) - 1).clamp(min=0)
        h = self.model.decode(ids, positions, self._self_mask(pmask, ids.shape[1]), mem_kv, mem_mask, hidden=True,
                              share=share)
        return h[:, -1]

    @property
    def feature_dim(self) -> int:
        return self.cfg.d_model

    FREEZE_PARTS = ("none", "encoder", "memory")

    def freeze(self, part: str) -> "TinyPlanner":
        """Freeze ``encoder`` (the convolutional frame encoder) or ``memory`` (everything that builds the frame
        memory: encoder, role/slot/recency embeddings, temporal attention, text conditioning), leaving the
        decoder trainable (its token embeddings, which the text conditioning also reads, included); ``none``
        changes nothing. Returns self."""
        if part not in self.FREEZE_PARTS:
            from robosteer.registry import did_you_mean

            raise RobosteerError(f"unknown --freeze {part!r}{did_you_mean(part, list(self.FREEZE_PARTS))}")
        m = self.model
        mods = {"none": [], "encoder": [m.encoder],
                "memory": [m.encoder, m.role, m.slot, m.recency, m.cond, m.temporal]}[part]
        for mod in mods:
            if mod is not None:
                for q in mod.parameters():
                    q.requires_grad_(False)
        return self

    def reference(self) -> "TinyPlanner":
        """A frozen copy (for the KL term of the RL losses)."""
        ref = copy.deepcopy(self)
        ref._token = object()  # its own weights: never served the policy's cached frame memories
        for p in ref.model.parameters():
            p.requires_grad_(False)
        ref.model.eval()
        return ref

    def save(self, directory: str | Path) -> Path:
        from safetensors.torch import save_file

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / "model.safetensors.tmp"
        save_file({k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}, str(tmp))
        tmp.replace(d / "model.safetensors")
        write_planner_config(d, {"backend": "tiny", "tiny": asdict(self.cfg), "vocab": len(self.tokenizer)})
        return d

    @classmethod
    def load(cls, directory: str | Path) -> "TinyPlanner":
        from safetensors.torch import load_file

        d = Path(directory)
        meta = read_planner_config(d, "tiny")
        saved = dict(meta["tiny"])
        saved.setdefault("text_conditioning", False)  # checkpoints from before the conditioner existed
        saved.setdefault("temporal_attention", False)
        planner = cls(TinyConfig.from_dict(saved))
        if meta.get("vocab") != len(planner.tokenizer):
            raise ValueError(f"{d}: vocabulary size {meta.get('vocab')} != this tokenizer's {len(planner.tokenizer)}")
        planner.model.load_state_dict(load_file(str(d / "model.safetensors")))
        return planner


__all__ = ["TinyConfig", "TinyPlanner", "TinyVLM"]
