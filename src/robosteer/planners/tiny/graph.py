"""The tiny planner's decode on the device: one token a step over static buffers, a CUDA graph on CUDA.

On a GPU the host-driven loops of :mod:`robosteer.planners.tiny.decode` wait for the device after every token
(the choice is made on CPU generators) and launch some 60 small kernels per token: a 240k-parameter planner
decodes a few hundred calls a second whatever the batch. Here a whole step stays on the device and reads and
writes only static buffers (:class:`robosteer.planners.graphs.GraphSteps`, the mechanism the ``hf`` backend's
decode loop uses):

* feed each row's last token at its position, write its keys and values into a fixed self-attention cache at a
  slot held in a device tensor, cross-attend to the row's frame memory (copied per row, padded to a bucket of
  frames and masked), the head;
* choose the next token the way :func:`~robosteer.planners.tiny.decode.fast_decode_loop` does: greedy
  ``argmax``, or a seeded draw ``argmax(p / E)`` where ``E`` is the counter-based ``Exp(1)`` noise of the row's
  key and the token index (:mod:`robosteer.planners.noise`), computed inside the step from the device-held
  index (so the same seeds pick the same tokens as the host loops, up to the logits' last bits); the grammar,
  when constrained, as tables of masks and transitions;
* record the token and its log-probability in ``[B, budget]`` buffers.

The host reads the outputs once at the end (and checks every ``check_every`` steps whether every row has
emitted EOS). Batches are padded to a power of two of rows, memories to 4, 8 or 16 frames and the cache to a multiple of 32
slots, so a rollout's calls replay a few graphs (a capture costs more than the padded rows).
Unseeded sampling (one generator for the batch) keeps the host loop.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from robosteer.planners.base import Completion
from robosteer.planners.graphs import GraphSteps, pow2_bucket
from robosteer.planners.noise import exp_noise, race, token_codes
from robosteer.planners.tokenizer import EOS

FRAME_BUCKET = 4  # frame memories are padded to at least this many frames (64 tokens each), then powers of two


class TinyDecodeGraph(GraphSteps):
    """Greedy / seeded-sampled decoding of a tiny planner's batch, one static-shape step per token."""

    name = "tiny decode graph"

    def __init__(self, planner: Any, use_graph: bool = True):
        super().__init__(use_graph)
        self.pl = planner
        self.check_every = 4  # steps between checks whether every row has ended (each one waits for the device)
        self._tables: dict[str, Tensor] | None = None

    def _grammar(self, device: torch.device) -> dict[str, Tensor]:
        if self._tables is None or self._tables["mask"].device != device:
            index, masks, trans = self.pl.grammar.tables()
            self._tables = {"mask": masks.to(device), "trans": trans.to(device),
                            "start": torch.tensor(index[self.pl.grammar.start()])}
        return self._tables

    # ------------------------------------------------------------------ one step
    def _pick(self, st: dict[str, Any], logits: Tensor) -> None:
        """Choose each row's next token from ``logits`` [B, V]; record it at column ``st["t"]``; advance."""
        scaled = logits / st["div"]
        if st["constrained"]:
            scaled = scaled + st["gmask"].index_select(0, st["gstate"])
        logp = F.log_softmax(scaled.float(), dim=-1)
        if st["sample"]:
            nxt = race(logp.exp(), exp_noise(st["keys"], st["t"], st["codes"]))
        else:
            nxt = logp.argmax(-1)
        st["out_tok"].index_copy_(1, st["t"], nxt[:, None])
        st["out_lp"].index_copy_(1, st["t"], logp.gather(1, nxt[:, None]))
        if st["constrained"]:
            st["gstate"].copy_(st["trans"][st["gstate"], nxt])
        st["tok"].copy_(nxt)
        st["t"].add_(1)

    def _step(self, st: dict[str, Any]) -> None:
        m = self.pl.model
        st["smask"].index_fill_(3, st["slot"], True)  # the fed token's own slot
        x = m.tok(st["tok"][:, None]) + m.pos(st["pos"].clamp(max=self.pl.cfg.max_len - 1)[:, None])
        for k, blk in enumerate(m.blocks):
            x = blk(x, st["smask"], (st["mk"][k], st["mv"][k]), st["mmask"], st["caches"][k])
        self._pick(st, m.head(m.ln_f(x))[:, 0])
        st["pos"].add_(1)
        st["slot"].add_(1)

    # ------------------------------------------------------------------ buffers
    def _buffers(self, b: int, length: int, mem: int, budget: int, sample: bool, constrained: bool,
                 dtype: torch.dtype, device: torch.device) -> dict[str, Any]:
        cfg, vocab = self.pl.cfg, self.pl.model.head.out_features
        h, dh, layers = cfg.n_heads, cfg.d_model // cfg.n_heads, cfg.n_layers
        size = torch.empty((), dtype=dtype).element_size()
        nbytes = 2 * layers * b * h * (length + mem) * dh * size

        def build() -> dict[str, Any]:
            slot = torch.zeros(1, dtype=torch.long, device=device)
            st: dict[str, Any] = {
                "slot": slot, "t": torch.zeros(1, dtype=torch.long, device=device),
                "tok": torch.zeros(b, dtype=torch.long, device=device),
                "pos": torch.zeros(b, dtype=torch.long, device=device),
                "smask": torch.zeros((b, 1, 1, length), dtype=torch.bool, device=device),
                "mmask": torch.zeros((b, 1, 1, mem), dtype=torch.bool, device=device),
                "mk": [torch.zeros((b, h, mem, dh), dtype=dtype, device=device) for _ in range(layers)],
                "mv": [torch.zeros((b, h, mem, dh), dtype=dtype, device=device) for _ in range(layers)],
                "caches": [{"k": torch.zeros((b, h, length, dh), dtype=dtype, device=device),
                            "v": torch.zeros((b, h, length, dh), dtype=dtype, device=device), "slot": slot}
                           for _ in range(layers)],
                "out_tok": torch.zeros((b, budget + 1), dtype=torch.long, device=device),
                "out_lp": torch.zeros((b, budget + 1), dtype=torch.float32, device=device),
                "div": torch.ones((), dtype=torch.float32, device=device),
                "sample": sample, "constrained": constrained,
                "keys": torch.zeros(b, dtype=torch.long, device=device) if sample else None,
                "codes": token_codes(vocab, device) if sample else None,
            }
            if constrained:
                tab = self._grammar(device)
                st.update(gmask=tab["mask"], trans=tab["trans"],
                          gstate=torch.zeros(b, dtype=torch.long, device=device))
            return st

        key = (b, length, mem, budget, sample, constrained, dtype, str(device))
        return self._keep_state(key, nbytes, build)

    # ------------------------------------------------------------------ a call
    @torch.no_grad()
    def decode(self, key_mask: Tensor, mem_kv: list, mem_mask: Tensor, caches: list[dict], last: Tensor,
               pos: Tensor, rows: Tensor | None, budget: int, sample: bool, temperature: float,
               keys: Tensor | None) -> list[Completion]:
        """Decode the batch whose prompt pass left ``caches`` (per layer ``k``/``v`` [B, h, P, dh], one row per
        request), the prompt mask ``key_mask`` [B, P], the logits ``last`` [B, V] and each row's last prompt
        position ``pos`` [B]; ``mem_kv`` / ``mem_mask`` hold R memories, ``rows`` [B] which one each request reads
        (None: row order). ``keys`` [B]: each row's sampling key (seeded sampling), None for greedy."""
        n, p = key_mask.shape
        dev = last.device
        b = pow2_bucket(n)
        m = mem_mask.shape[-1]
        mem = 64 * max(FRAME_BUCKET, pow2_bucket(-(-m // 64)))  # 4, 8 or 16 frames
        length = -(-(p + budget) // 32) * 32
        dtype = mem_kv[0][0].dtype
        constrained = bool(self.pl.cfg.constrained)
        st = self._buffers(b, length, mem, budget, sample, constrained, dtype, dev)
        graphed = self.graphed(st)  # a capture's warm-up step runs before the buffers are filled
        fill_host = torch.cat([torch.arange(n), torch.zeros(b - n, dtype=torch.long)])  # padding copies row 0
        fill = fill_host.to(dev)
        mrows = fill if rows is None else rows.to(dev).index_select(0, fill)
        for k in range(len(caches)):
            st["caches"][k]["k"][:, :, :p].copy_(caches[k]["k"].index_select(0, fill))
            st["caches"][k]["v"][:, :, :p].copy_(caches[k]["v"].index_select(0, fill))
            st["mk"][k][:, :, :m].copy_(mem_kv[k][0].index_select(0, mrows))
            st["mv"][k][:, :, :m].copy_(mem_kv[k][1].index_select(0, mrows))
        st["mmask"].zero_()
        st["mmask"][..., :m].copy_(mem_mask.index_select(0, mrows))
        st["smask"].zero_()
        st["smask"][:, 0, 0, :p].copy_(key_mask.index_select(0, fill))
        st["slot"].fill_(p)
        st["t"].zero_()
        st["pos"].copy_(pos.index_select(0, fill) + 1)
        st["div"].fill_(temperature if sample else 1.0)
        if constrained:
            st["gstate"].fill_(int(self._grammar(dev)["start"]))
        if sample:
            st["keys"].copy_(keys.index_select(0, fill_host))
        self._pick(st, last.index_select(0, fill))  # the first token, from the prompt's last position
        steps = 1
        while steps < budget:
            self.run(st, graphed)
            steps += 1
            if steps % self.check_every == 0 and bool((st["out_tok"][:n, :steps] == EOS).any(1).all()):
                break
        ids, lps = st["out_tok"][:n, :steps].tolist(), st["out_lp"][:n, :steps].tolist()
        out = []
        for t, lp in zip(ids, lps):
            end = t.index(EOS) + 1 if EOS in t else len(t)
            out.append(Completion(self.pl.tokenizer.decode(t[:end]), t[:end], lp[:end]))
        return out


__all__ = ["FRAME_BUCKET", "TinyDecodeGraph"]
