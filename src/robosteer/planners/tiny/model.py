"""The tiny planner's network, ``TinyVLM``: a shared convolutional frame encoder, frame embeddings (role, slot,
recency), optional text conditioning and temporal attention over the frames, and a pre-LN decoder that
cross-attends to every patch token of every frame shown."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robosteer.planners.tiny_config import TinyConfig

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


SHORT_QUERY = 4  # on CUDA, attention of at most this many query tokens runs as two matrix products (_attend)


def _attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> Tensor:
    """``softmax(q k^T / sqrt(dh), masked) v`` for q [B, h, T, dh], k / v [B, h, S, dh], mask [B, 1, T|1, S].

    On CUDA a decode step's few queries go through two batched matrix products: the fused attention kernels
    tile 64 queries at a time, so one query pays for 64 (measured: 95% of a graph-decoded step of 1,024 rows over
    a 1,024-token memory); the products read every key and value once. Elsewhere, and for longer queries,
    ``scaled_dot_product_attention``. The two agree to float rounding."""
    if q.is_cuda and q.shape[2] <= SHORT_QUERY:
        s = torch.matmul(q, k.transpose(-1, -2)) * (q.shape[-1] ** -0.5)
        s = s.masked_fill(~mask, float("-inf"))
        return torch.matmul(torch.softmax(s, dim=-1), v)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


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
            if "slot" in cache:  # static buffers (the graph decode): one token written at a device-held index
                cache["k"].index_copy_(2, cache["slot"], k)
                cache["v"].index_copy_(2, cache["slot"], v)
                k, v = cache["k"], cache["v"]
            elif "cap" in cache:  # preallocated for ``cap`` positions: each step writes its slice, nothing is copied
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
        a = _attend(q, k, v, self_mask)
        x = x + self.proj(a.transpose(1, 2).reshape(b, t, d))
        xq = self._split(self.xq(self.ln2(x)))  # [B, h, T, dh]
        if share is None:
            a = _attend(xq, mem_kv[0], mem_kv[1], mem_mask)
        else:
            groups, where = share
            r, n = groups.shape
            h, dh = xq.shape[1], xq.shape[3]
            qg = xq[groups.flatten()].view(r, n, h, t, dh).transpose(1, 2).reshape(r, h, n * t, dh)
            a = _attend(qg, mem_kv[0], mem_kv[1], mem_mask)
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
