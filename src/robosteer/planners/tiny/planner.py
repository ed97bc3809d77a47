"""The ``tiny`` planner backend: the request layout (frames, instruction, window and keyframe buffer), the
frame and memory caches, ``generate`` over the decode loops of :mod:`robosteer.planners.tiny.decode`, the
teacher-forced pass of the RL losses, freezing, save and load. The network is
:class:`robosteer.planners.tiny.model.TinyVLM`."""

from __future__ import annotations

import copy
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from robosteer.errors import RobosteerError
from robosteer.planners.base import (Completion, Planner, PlannerRequest, read_planner_config, register_planner,
                                     write_planner_config)
from robosteer.planners.grammar import OutputGrammar
from robosteer.planners.noise import row_keys
from robosteer.planners.prompt import frame_key, keep_on, pooled
from robosteer.planners.scoring import TeacherForced
from robosteer.planners.tiny.decode import DRAFT, _decode_threads, decode_loop, fast_decode_loop
from robosteer.planners.tiny.model import MAX_KEYFRAMES, MAX_WINDOW, TinyVLM
from robosteer.planners.tiny_config import TinyConfig
from robosteer.planners.tokenizer import EOS, PAD, Tokenizer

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
    graph_decode = "cuda"  # the on-device decode (planners/tiny/graph.py): "cuda" on CUDA devices, "always" (also
    # eagerly elsewhere: tests), "never" (the host loops, for benchmarks and agreement tests)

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

    @property
    def frame_size(self) -> int:
        """Frames are pooled to this size before the encoder (env worker processes send them pooled)."""
        return self.cfg.image_size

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
        keyframe buffer, the window that slides by a few frames) or scored by the learner is encoded once; frames
        that share one image (episodes in the same state) are encoded once in a call."""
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
            distinct: dict[int, int] = {}  # id(pooled pixels) -> row: frames sharing an image are encoded once
            pix, row = [], []
            for j in todo:
                img = blank if frames[j] is None else pooled(frames[j], size)
                r = distinct.setdefault(id(img), len(pix))
                if r == len(pix):
                    pix.append(img)
                row.append(r)
            enc = self.model.encoder(_normalize(np.stack(pix), self.device))
            if tag is None:  # nothing cached (the encoder trains): one gather, not a select per frame (under
                # autograd each select's backward writes a zero tensor of the whole batch's patches)
                return enc[torch.tensor(row, device=self.device)] if len(pix) < len(row) else enc
            for j, r in zip(todo, row):
                e = enc[r]
                out[j] = e
                if frames[j] is not None:
                    keep_on(frames[j], "_tiny_patch", (tag, frames[j]._small, e))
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
        memo: dict = {}  # frames sharing an image (episodes in the same state) pool and digest it once
        for i, r in enumerate(requests):
            kf, win = r.keyframes[-MAX_KEYFRAMES:], r.window[-MAX_WINDOW:]
            key = (r.instruction, len(kf), *(frame_key(f, size, memo) for f in list(kf) + list(win)))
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
        ids = np.full((len(enc), p), PAD, np.int64)
        mask = np.zeros((len(enc), p), bool)
        for i, e in enumerate(enc):
            ids[i, p - len(e) :] = e
            mask[i, p - len(e) :] = True
        return torch.from_numpy(ids).to(self.device), torch.from_numpy(mask).to(self.device)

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
        keys = row_keys(seeds) if (sample and seeds is not None) else None  # seeded: noise from (seed, t, token)
        ids, key_mask = self._prompts(requests)
        mem_kv, mem_mask, share = self._memory_kv(requests, ids, key_mask)
        budget = min(self.cfg.max_new_tokens, self.cfg.max_len - ids.shape[1])
        graph = self._use_graph(sample, keys)  # the device decode reads plain caches; the fast loop preallocates
        fast = self.fast_decode
        caches: list[dict] = [{"cap": ids.shape[1] + budget * (1 + self.DRAFT)} if fast and not graph else {}
                              for _ in self.model.blocks]
        positions = (key_mask.cumsum(1) - 1).clamp(min=0)
        if fast:
            last = self._prompt_pass(ids, key_mask, positions, mem_kv, mem_mask, caches, share)
        else:
            logits = self.model.decode(ids, positions, self._self_mask(key_mask, ids.shape[1]), mem_kv, mem_mask,
                                       caches, share=share)
            last = logits[:, -1]
        if graph:
            rows = None if share is None else self._readers(share)[1]
            return self._graph().decode(key_mask, mem_kv, mem_mask, caches, last, positions[:, -1], rows, budget,
                                        sample, temperature, keys)
        pos = positions[:, -1]
        states = [self.grammar.start() for _ in range(b)] if self.cfg.constrained else None
        loop = self._fast_decode_loop if fast else self._decode_loop
        with _decode_threads(self.device, b):
            return loop(b, ids, key_mask, mem_kv, mem_mask, caches, last, pos, states, budget, sample, temperature,
                        keys, share)

    def _use_graph(self, sample: bool, keys: Tensor | None) -> bool:
        """Whether this call decodes on the device: greedy or seeded sampling (an unseeded draw shares one
        generator across the batch, which only the host loop reproduces), on CUDA unless told otherwise."""
        mode = self.graph_decode
        if mode not in ("cuda", "always", "never"):
            raise RobosteerError(f"TinyPlanner.graph_decode must be cuda, always or never, got {mode!r}")
        if (sample and keys is None) or not self.fast_decode or mode == "never":
            return False
        return mode == "always" or self.device.type == "cuda"

    def _graph(self) -> Any:
        """The device decode (built on first use; its kept buffers and graphs live with this planner)."""
        g = self.__dict__.get("_graph_decode")
        if g is None:
            from robosteer.planners.tiny.graph import TinyDecodeGraph

            g = self.__dict__["_graph_decode"] = TinyDecodeGraph(self)
        return g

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

    _decode_loop = decode_loop
    DRAFT = DRAFT
    _fast_decode_loop = fast_decode_loop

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
        comp_np = np.full((b, t), PAD, np.int64)
        cmask_np = np.zeros((b, t), bool)
        for i, s in enumerate(seqs):
            comp_np[i, : len(s[:t])] = s[:t]
            cmask_np[i, : len(s[:t])] = True
        comp, cmask = torch.from_numpy(comp_np).to(self.device), torch.from_numpy(cmask_np).to(self.device)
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
        graph = self.__dict__.pop("_graph_decode", None)  # its buffers and CUDA graphs are this planner's own
        try:
            ref = copy.deepcopy(self)
        finally:
            if graph is not None:
                self._graph_decode = graph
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
