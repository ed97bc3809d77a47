"""The tiny planner's token loops: ``decode_loop`` (one token a pass, the reference) and ``fast_decode_loop``
(the same tokens and log-probabilities in fewer passes). Both take the planner (``pl``: its model, grammar,
tokenizer, device) and the prompt's state from :meth:`TinyPlanner._generate`."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from robosteer.planners.base import Completion
from robosteer.planners.noise import exp_noise, race, token_codes
from robosteer.planners.tokenizer import EOS, PAD

DRAFT = 2  # forced tokens drafted after a row's last one (the grammar's longest forced run)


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


def decode_loop(pl: Any, b, ids, key_mask, mem_kv, mem_mask, caches, last, pos, states, budget, sample,
                 temperature, keys, share=None) -> list[Completion]:
    """One token a pass for every row. ``keys``: each row's sampling key (:func:`robosteer.planners.noise.row_keys`:
    token ``t`` of a row is its exponential race over the noise of ``(key, t)``), or None: greedy, or one
    generator for the batch (``pl._gen``)."""
    codes = token_codes(last.shape[-1]) if keys is not None else None
    out_ids: list[list[int]] = [[] for _ in range(b)]
    out_lp: list[list[float]] = [[] for _ in range(b)]
    done = torch.zeros(b, dtype=torch.bool, device=pl.device)
    for step in range(budget):
        scaled = last / (temperature if sample else 1.0)
        if states is not None:
            scaled = scaled + pl.grammar.mask(states).to(scaled.device)
        logp = F.log_softmax(scaled.float(), dim=-1).cpu()  # the choice is made on the host
        if not sample:
            nxt = logp.argmax(-1)
        elif keys is not None:
            nxt = race(logp.exp(), exp_noise(keys, step, codes))
        else:
            nxt = torch.multinomial(logp.exp(), 1, generator=pl._gen)[:, 0]
        ended = done.cpu()
        for i in range(b):
            if not ended[i]:
                out_ids[i].append(int(nxt[i]))
                out_lp[i].append(float(logp[i, nxt[i]]))
                if states is not None:
                    states[i] = pl.grammar.advance(states[i], int(nxt[i]))
        nxt = nxt.to(pl.device)
        done |= nxt == EOS
        if bool(done.all()):
            break
        key_mask = torch.cat([key_mask, torch.ones(b, 1, dtype=torch.bool, device=pl.device)], 1)
        pos = pos + 1
        logits = pl.model.decode(nxt[:, None], pos[:, None], pl._self_mask(key_mask, 1), mem_kv, mem_mask, caches,
                                   share=share)
        last = logits[:, -1]
    return [Completion(pl.tokenizer.decode(t), t, lp) for t, lp in zip(out_ids, out_lp)]


def fast_decode_loop(pl: Any, b, ids, key_mask, mem_kv, mem_mask, caches, last, pos, states, budget, sample,
                      temperature, keys, share=None) -> list[Completion]:
    """:func:`decode_loop`'s tokens and log-probabilities in fewer, cheaper passes.

    * Jump-forward with a check: after each sampled token the tokens the output grammar forces next (`` at <``
      after the object, ``>", "keyframe_positions": [`` after the last digit, the end after ``]}``) are fed
      in the same pass as drafts. The row samples each position in order from the model's own distribution,
      with its own noise, exactly as one token a pass would; a draft counts only where the sample equals
      it, and the first sample that differs is kept and fed next. An unconstrained model is checked like any
      other: drafts steer nothing, they only let one pass read the memory for several tokens.
    * The self-attention caches are written in place (``caches`` preallocated); a seeded sample is the row's
      exponential race over the noise of its key and token index, as in the plain loop.
    * Once at least half of the rows in the batch have ended they leave it (their caches, and the memories no
      live row reads, are dropped).

    Rows are independent in every layer, so a row's values do not depend on which rows share its batch; an
    unseeded sample (one generator for the batch) runs one token a pass for every row to the end, as the
    plain loop does."""
    g = pl.grammar
    out_ids: list[list[int]] = [[] for _ in range(b)]
    out_lp: list[list[float]] = [[] for _ in range(b)]
    live = list(range(b))  # original row of each row in the batch
    ended = [False] * b  # per row in the batch
    gst = [g.start() for _ in range(b)]  # grammar state after each original row's tokens
    inverse = list(range(b)) if share is None else pl._readers(share)[1].tolist()  # row -> memory
    exact = not sample or keys is not None  # every row's draws its own: drafts and compaction are safe
    codes = token_codes(last.shape[-1]) if keys is not None else None
    div = temperature if sample else 1.0
    logits = last[:, None]  # [B, L, V]: the distributions of this pass's positions
    drafts: list[list[int]] = [[] for _ in range(b)]  # fed after each row's last token in this pass
    dev = pl.device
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
        logp = F.log_softmax(scaled.float(), dim=-1).cpu()  # the choice is made on the host
        probs = logp.exp() if sample and keys is not None else None
        going = [j for j in range(n) if not ended[j]]
        feed: list[int] = [EOS] * n  # the token each row feeds next
        accepted = [0] * n
        for k in range(length):
            if not going:
                break
            if not sample:
                toks = logp[going, k].argmax(-1).tolist()
            elif keys is not None:
                rows = [live[j] for j in going]
                index = torch.tensor([len(out_ids[i]) for i in rows])  # each row's token index
                toks = race(probs[going, k], exp_noise(keys[rows], index, codes)).tolist()
            else:  # one generator for the batch: every row draws, as in the plain loop (no drafts here)
                every = torch.multinomial(logp[:, 0].exp(), 1, generator=pl._gen)[:, 0].tolist()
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
            share = pl._share_layout(inverse, len(kinds))
            for c in caches:
                c["k"], c["v"] = c["k"].index_select(0, sel), c["v"].index_select(0, sel)
            key_mask, pos = key_mask.index_select(0, sel), pos.index_select(0, sel)
        n = len(live)
        drafts = [g.forced(gst[i], min(DRAFT, budget - len(out_ids[i]) - 1)) if exact and not ended[j] else []
                  for j, i in enumerate(live)]
        length = 1 + max(len(d) for d in drafts)
        inp = torch.full((n, length), PAD, dtype=torch.long)
        new_keys = torch.zeros((n, length), dtype=torch.bool)
        for j in range(n):
            seq = [feed[j]] + drafts[j]
            inp[j, : len(seq)] = torch.tensor(seq)
            new_keys[j, : len(seq)] = True
        key_mask = torch.cat([key_mask, new_keys.to(dev)], 1)
        positions = (pos[:, None] + torch.arange(length, device=dev)).clamp(max=pl.cfg.max_len - 1)
        logits = pl.model.decode(inp.to(dev), positions, pl._self_mask(key_mask, length), mem_kv, mem_mask,
                                   caches, share=share)
    return [Completion(pl.tokenizer.decode(t), t, lp) for t, lp in zip(out_ids, out_lp)]
