"""The ``hf`` planner backend: a Qwen2.5-VL / Qwen3-VL checkpoint through transformers, LoRA through peft.

``HFPlanner(HFConfig(model="/path/to/Qwen3-VL-4B-Instruct"))`` (or ``--planner hf --model PATH`` on the CLI)
implements the trainable planner interface, so SFT, ``train``, ``eval`` and ``probe`` run unchanged:

* prompts follow the MemER layout (:mod:`robosteer.planners.prompt`), rendered by the checkpoint's own chat
  template; each frame becomes ``<|vision_start|><|image_pad|>*n<|vision_end|>`` with ``n`` the merged patch
  count, and pixels are patchified in NumPy (:mod:`.vision`);
* ``generate`` is batched and returns token ids with per-token log-probabilities; sampling draws from
  per-request counter-based noise when seeds are given (a group's episodes are reproducible alone or batched);
  ``decode=graph`` runs robosteer's own decode loop (:mod:`.decode`) after a prefill (:mod:`.prefill`);
* ``logprobs`` / ``token_stats`` recompute them with gradient (only the completion positions get logits);
* LoRA (:mod:`.adapters`) on the language model's attention projections; the vision tower stays frozen unless
  ``freeze_vision=False``; every base weight is frozen; the KL reference is the same weights with the adapter
  switched, so no second copy of the base weights is made;
* checkpoints hold the adapter only (``adapter/``) plus ``config.json`` naming the base model folder.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from robosteer.errors import RobosteerError
from robosteer.planners.base import (Completion, Planner, PlannerRequest, read_planner_config, register_planner,
                                     write_planner_config)
from robosteer.planners.hf.adapters import AdapterMixin
from robosteer.planners.hf.config import IMAGE_PAD, MAX_KEYFRAMES, MAX_WINDOW, HFConfig
from robosteer.planners.hf.decode import DecodeMixin
from robosteer.planners.hf.prefill import PrefillMixin, weights_ident
from robosteer.planners.hf.sampling import _ban, _Pick
from robosteer.planners.hf.vision import FrameProcessor, VisionCache, batch_vision_attention
from robosteer.planners.prompt import KEYFRAME_HEADER, SYSTEM, WINDOW_HEADER
from robosteer.planners.scoring import TeacherForced


def _resolve_model_path(model: str) -> str:
    if not model:
        raise RobosteerError("the hf planner needs a model: --model PATH (a local Qwen2.5-VL / Qwen3-VL folder; "
                             "`robosteer hf tiny-model --out DIR` writes a small random one)")
    p = Path(model).expanduser()
    if p.is_dir():
        if not (p / "config.json").is_file():
            raise RobosteerError(f"--model {model}: no config.json in that folder (not a transformers checkpoint)")
        return str(p.resolve())
    if p.exists() or model.startswith((".", "/", "~")) or model.count("/") != 1:
        raise RobosteerError(f"--model {model}: no such checkpoint folder")
    return model  # a hub id: only works where the network allows


@register_planner("hf")
class HFPlanner(PrefillMixin, DecodeMixin, AdapterMixin, TeacherForced, Planner):
    """The ``hf`` backend. ``HFPlanner(model=PATH)`` starts a fresh LoRA; ``HFPlanner.load(dir)`` restores."""

    def __init__(self, cfg: HFConfig | None = None, adapter: str | Path | None = None, **overrides: Any):
        self.cfg = cfg or HFConfig.from_dict(overrides)
        from transformers import AutoModelForImageTextToText, AutoTokenizer
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
        hf_logging.set_verbosity_error()
        path = _resolve_model_path(self.cfg.model)
        try:
            tokenizer = AutoTokenizer.from_pretrained(path)
            base = AutoModelForImageTextToText.from_pretrained(path, dtype=self._dtype(),
                                                               attn_implementation=self.cfg.attn_implementation)
        except (OSError, ValueError, KeyError) as e:
            raise RobosteerError(f"cannot load --model {self.cfg.model}: {str(e).splitlines()[0][:200]}") from None
        pp_file = Path(path) / "preprocessor_config.json"
        self._setup(base, tokenizer, json.loads(pp_file.read_text()) if pp_file.is_file() else {}, adapter)

    @classmethod
    def from_parts(cls, base: Any, tokenizer: Any, preprocessor: dict[str, Any], cfg: HFConfig | None = None,
                   adapter: str | Path | None = None) -> "HFPlanner":
        """A planner around a model already in memory (benchmarks build a random 4B model on the GPU)."""
        self = cls.__new__(cls)
        self.cfg = cfg or HFConfig(model="(in memory)")
        self._setup(base, tokenizer, preprocessor, adapter)
        self.device = next(base.parameters()).device
        return self

    def _dtype(self) -> torch.dtype:
        return {"auto": torch.float32, "float32": torch.float32, "bfloat16": torch.bfloat16,
                "float16": torch.float16}[self.cfg.dtype]

    def _setup(self, base: Any, tokenizer: Any, preprocessor: dict[str, Any], adapter: str | Path | None) -> None:
        from transformers import GenerationConfig

        self.tokenizer = tokenizer
        self.frames = FrameProcessor(preprocessor, self.cfg.image_size)
        vocab = self.tokenizer.get_vocab()
        self.image_token_id = int(base.config.image_token_id)
        self.vision_start_id = int(vocab.get("<|vision_start|>", getattr(base.config, "vision_start_token_id", -1)))
        self.pad_id = int(self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None
                          else vocab.get("<|endoftext|>", 0))
        self.eos_ids = sorted({vocab[t] for t in ("<|im_end|>", "<|endoftext|>") if t in vocab}
                              | ({int(self.tokenizer.eos_token_id)} if self.tokenizer.eos_token_id is not None else set()))
        self.end_id = vocab.get("<|im_end|>", self.eos_ids[0])  # appended to SFT targets (the chat turn end)
        self.banned = torch.tensor(sorted({vocab[t] for t in ("<|image_pad|>", "<|video_pad|>", "<|vision_start|>",
                                                               "<|vision_end|>") if t in vocab}), dtype=torch.long)
        # our own decoding settings only: a checkpoint's generation_config.json (sampling, repetition penalty)
        # must not change what the policy emits or the log-probabilities we record
        base.generation_config = GenerationConfig(do_sample=False, eos_token_id=self.eos_ids, pad_token_id=self.pad_id,
                                                  max_new_tokens=self.cfg.max_new_tokens)
        for p in base.parameters():
            p.requires_grad_(False)
        if self.cfg.grad_checkpointing:  # active in train mode only (transformers' rule); non-reentrant: no
            # input needs requires_grad for the LoRA weights inside a checkpointed layer to get gradients
            kw = {"use_reentrant": False}
            if hasattr(base, "activation_checkpointing_enable"):  # the name from 5.2x on
                base.activation_checkpointing_enable(activation_checkpointing_kwargs=kw)
            else:
                base.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kw)
        from peft import LoraConfig, PeftModel, get_peft_model

        if adapter is not None:
            self.model = PeftModel.from_pretrained(base, str(adapter), is_trainable=True)
        else:
            torch.manual_seed(self.cfg.seed)
            lcfg = LoraConfig(r=self.cfg.lora_rank, lora_alpha=self.cfg.lora_alpha, lora_dropout=self.cfg.lora_dropout,
                              target_modules=self._target_regex(), bias="none")
            self.model = get_peft_model(base, lcfg)
        self.model.eval()
        self._gen = torch.Generator().manual_seed(self.cfg.seed + 1)
        self.device = torch.device("cpu")
        self._text_cache: dict[tuple, list[int]] = {}
        inner = self.model.base_model.model.model
        if self.cfg.vision_attention == "batched" and hasattr(inner, "visual"):
            batch_vision_attention(inner.visual)
        self.vision_cache = (VisionCache(inner, self.cfg.vision_cache) if self.cfg.vision_cache > 0
                             and self.cfg.freeze_vision and hasattr(inner, "get_image_features") else None)

    def to(self, device: str | torch.device) -> "HFPlanner":
        """Move to ``device``; with ``dtype=auto`` base weights become bfloat16 on CUDA (LoRA stays float32)."""
        self.device = torch.device(device)
        if self.cfg.dtype == "auto" and self.device.type == "cuda":
            for name, p in self.model.named_parameters():
                if "lora_" not in name:
                    p.data = p.data.to(torch.bfloat16)
        self.model.to(self.device)
        self.clear_caches(vision=False)  # graphs, buffers and prefixes of the old placement: never read again
        return self

    def clear_caches(self, vision: bool = True, graphs: bool = True) -> None:
        """Drop what earlier calls kept: kept prompt prefixes, (with ``graphs``) decode graphs and static KV
        buffers and (with ``vision``) the frames' visual embeddings. A gradient pass and :meth:`to` do this
        themselves (not the frames, which a frozen tower never changes); call it after editing weights through
        ``.data``, which the prefixes' weight check cannot see."""
        if graphs and getattr(self, "_loop", None) is not None:
            self._loop.release()
        if getattr(self, "_prefixes", None) is not None:
            self._prefixes.clear()
        if vision and self.vision_cache is not None:
            self.vision_cache.clear()

    # ------------------------------------------------------------------ inputs

    def _messages(self, r: PlannerRequest, nk: int, nw: int) -> list[dict]:
        content: list[dict] = [{"type": "text", "text": f"Task: {r.instruction}\n{KEYFRAME_HEADER}\n"}]
        for k in range(nk):
            content += [{"type": "text", "text": f"Keyframe {k + 1}: "}, {"type": "image"}, {"type": "text", "text": "\n"}]
        if not nk:
            content.append({"type": "text", "text": "(none)\n"})
        content.append({"type": "text", "text": f"{WINDOW_HEADER}\n"})
        for k in range(nw):
            content += [{"type": "text", "text": f"Frame {k + 1}: "}, {"type": "image"}]
            if k + 1 < nw:
                content.append({"type": "text", "text": "\n"})
        return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": content}]

    def _encode(self, r: PlannerRequest) -> tuple[list[int], list[np.ndarray], list[tuple[int, int, int]], list]:
        """Prompt token ids (image pads expanded), patches, grids and frame keys of one request."""
        kf, win = list(r.keyframes[-MAX_KEYFRAMES:]), list(r.window[-MAX_WINDOW:])
        vis = [self.frames.cached(f) for f in kf + win]
        grids = [g for _, g, _ in vis]
        key = (r.instruction, len(kf), len(win), tuple(grids))
        ids = self._text_cache.get(key)
        if ids is None:
            text = self.tokenizer.apply_chat_template(self._messages(r, len(kf), len(win)), tokenize=False,
                                                      add_generation_prompt=True)
            pieces = text.split(IMAGE_PAD)
            if len(pieces) != len(grids) + 1:
                raise RobosteerError(f"the chat template of {self.cfg.model} rendered {len(pieces) - 1} image "
                                     f"placeholders for {len(grids)} frames")
            m2 = self.frames.merge ** 2
            text = pieces[0] + "".join(IMAGE_PAD * (g[1] * g[2] // m2) + s for g, s in zip(grids, pieces[1:]))
            ids = list(self.tokenizer(text, add_special_tokens=False)["input_ids"])
            if len(self._text_cache) > 4096:
                self._text_cache.clear()
            self._text_cache[key] = ids
        return ids, [p for p, _, _ in vis], grids, [k for _, _, k in vis]

    def _batch(self, requests: list[PlannerRequest], completions: list[list[int]] | None = None,
               pack: bool = True) -> tuple[dict[str, Tensor], int]:
        """Model inputs for a batch: prompts left-padded; with ``completions``, each prompt followed by its
        completion minus the last token, right-padded (teacher forcing). Returns (inputs, prompt width).
        With the vision cache on (and ``pack``), only the patches of frames it lacks are copied to the device;
        the next forward must be this batch's."""
        enc = [self._encode(r) for r in requests]
        p = max(len(e[0]) for e in enc)
        t = 0 if completions is None else max(1, max(len(c) for c in completions)) - 1
        b = len(requests)
        ids = torch.full((b, p + t), self.pad_id, dtype=torch.long)
        mask = torch.zeros((b, p + t), dtype=torch.long)
        for i, (e, _, _, _) in enumerate(enc):
            ids[i, p - len(e) : p] = torch.tensor(e, dtype=torch.long)
            mask[i, p - len(e) : p] = 1
            if completions is not None:
                c = completions[i][:-1]
                if c:
                    ids[i, p : p + len(c)] = torch.tensor(c, dtype=torch.long)
                    mask[i, p : p + len(c)] = 1
        dev = self.device
        inputs = {"input_ids": ids.to(dev), "attention_mask": mask.to(dev),
                  "mm_token_type_ids": (ids == self.image_token_id).long().to(dev),
                  **self._vision_inputs([k for e in enc for k in e[3]], [x for e in enc for x in e[1]],
                                        [g for e in enc for g in e[2]], pack)}
        return inputs, p

    def _vision_inputs(self, keys: list, patches: list[np.ndarray], grids: list, pack: bool = True) -> dict[str, Tensor]:
        """``pixel_values`` and ``image_grid_thw`` of the next forward's frames, which are named to the vision
        cache; with the cache on (and ``pack``) only the patches of frames it lacks go to the device."""
        pack = pack and self.vision_cache is not None  # the cache exists only over a frozen tower
        if pack:
            need = self.vision_cache.missing(keys)
            patches = [x for x, n in zip(patches, need) if n]
        if self.vision_cache is not None:
            self.vision_cache.expect(keys, packed=pack)
        pix = np.concatenate(patches) if patches else np.zeros((0, self.frames.dim), np.float32)
        dt = next(q for n, q in self.model.named_parameters() if "lora_" not in n).dtype
        return {"pixel_values": torch.from_numpy(pix).to(self.device, dt),
                "image_grid_thw": torch.tensor(grids, dtype=torch.long).reshape(-1, 3).to(self.device)}

    # ------------------------------------------------------------------ interface

    @torch.no_grad()
    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0,
                 seeds: list[int] | None = None) -> list[Completion]:
        if not requests:
            return []
        self.check_sampling(sample, temperature)
        if not sample:  # greedy: identical decisions (a group's first call) are decoded once
            keys = [self._request_key(r) for r in requests]
            first: dict = {}
            for i, k in enumerate(keys):
                if k is not None:
                    first.setdefault(k, i)
            uniq = sorted(set(first.values()) | {i for i, k in enumerate(keys) if k is None})
            if len(uniq) < len(requests):
                done = dict(zip(uniq, self._generate([requests[i] for i in uniq], False, temperature, None)))
                picked = [done[i if keys[i] is None else first[keys[i]]] for i in range(len(requests))]
                return [Completion(c.text, list(c.token_ids), list(c.logprobs)) for c in picked]
        return self._generate(requests, sample, temperature, seeds)

    def _distinct(self, requests: list[PlannerRequest], share: bool) -> list[int]:
        """Which distinct prompt each request is (requests with the same key share one; every request is its
        own when not ``share`` or when a frame has no key)."""
        slot: dict[Any, int] = {}
        index = []
        for i, r in enumerate(requests):
            key = self._request_key(r) if share else None
            index.append(slot.setdefault(("alone", i) if key is None else key, len(slot)))
        return index

    @functools.cached_property
    def _cache_kwarg(self) -> str:
        """The name ``forward`` gives the KV cache: ``past_key_values`` (5.17) or ``cache`` (later 5.x)."""
        from robosteer.hf_compat import cache_kwarg

        return cache_kwarg(self.model.base_model.model.forward)

    def _request_key(self, r: PlannerRequest) -> tuple | None:
        """What a decision's prompt is made of (instruction and frame keys), or None if a frame has no key."""
        frames = list(r.keyframes[-MAX_KEYFRAMES:]) + list(r.window[-MAX_WINDOW:])
        keys = [self.frames.cached(f)[2] for f in frames]
        return None if any(k is None for k in keys) else (r.instruction, len(r.keyframes[-MAX_KEYFRAMES:]), tuple(keys))

    def _run_generate(self, requests: list[PlannerRequest], sample: bool, pick: "_Pick") -> None:
        """One decoding pass over ``requests``; ``pick`` collects the tokens and log-probabilities."""
        from transformers import LogitsProcessorList

        if self.cfg.decode == "graph" or (self.cfg.decode == "auto" and self.device.type == "cuda"):
            self._generate_graph(requests, sample, pick)
        else:
            shared = self._shared_prefix(requests) if self.cfg.share_prefix and sample else None
            inputs = self._batch(requests)[0] if shared is None else shared
            self.model.generate(**inputs, logits_processor=LogitsProcessorList([pick]),
                                max_new_tokens=self.cfg.max_new_tokens)

    def _generate(self, requests: list[PlannerRequest], sample: bool, temperature: float,
                  seeds: list[int] | None) -> list[Completion]:
        pick = _Pick(sample, temperature, seeds if sample else None, self._gen, self.banned)
        was_training = self.model.training
        self.model.eval()
        if self.cfg.prefix_cache_gib > 0:  # what kept prefixes were computed with (outside the rollout copies)
            self._ident_now = weights_ident(self.model) + (self.cfg.lora_rollout_dtype, self.cfg.compile_blocks)
        try:
            with self._rollout_adapter():
                self._run_generate(requests, sample, pick)
        finally:
            self.model.train(was_training)
        ids = torch.stack(pick.ids, 1).cpu().tolist() if pick.ids else [[] for _ in requests]
        lps = torch.stack(pick.lps, 1).cpu().tolist() if pick.lps else [[] for _ in requests]
        out = []
        eos = set(self.eos_ids)
        for t, lp in zip(ids, lps):
            n = next((k + 1 for k, tok in enumerate(t) if tok in eos), len(t))
            text = self.tokenizer.decode(t[:n], skip_special_tokens=True)
            out.append(Completion(text, t[:n], lp[:n]))
        return out

    def completion_ids(self, text: str) -> list[int]:
        """Token ids of a target text (teacher forcing), the chat turn's end token appended."""
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"]) + [self.end_id]

    def _teacher_forced(self, requests: list[PlannerRequest], seqs: list[list[int]]) -> tuple[Tensor, Tensor]:
        if len(requests) != len(seqs):
            raise ValueError(f"{len(requests)} requests but {len(seqs)} completions")
        t = max(1, max(len(s) for s in seqs))
        if torch.is_grad_enabled():  # learning: the decode buffers' memory is needed (and kept prefixes go stale)
            self.clear_caches(vision=False)
        comps = [list(s) if s else [self.end_id] for s in seqs]
        if self.cfg.padding == "right":
            logits = _ban(self._teacher_forced_right(requests, comps, t).float(), self.banned)
        else:
            inputs, p = self._batch(requests, comps)
            out = self.model(**inputs, logits_to_keep=t, use_cache=False)
            logits = _ban(out.logits.float(), self.banned)  # [B, t, V]: predictions at positions p-1 .. p+t-2
        cmask = torch.zeros((len(seqs), t), dtype=torch.float32)
        for i, s in enumerate(seqs):
            cmask[i, : len(s)] = 1.0
        return logits, cmask.to(logits.device)

    def _teacher_forced_right(self, requests: list[PlannerRequest], comps: list[list[int]], t: int) -> Tensor:
        """Logits ``[B, t, V]`` of each completion's tokens, every sequence (prompt, then its completion but the
        last token) from slot 0 with the padding after it, under causal attention alone (no mask: no token can
        see a pad). Positions from :meth:`_positions`, the completion continuing the prompt's last text
        position; the final norm's output is gathered at the predicting slots before ``lm_head``."""
        inputs, p = self._batch(requests)
        ids, mask, mm = inputs["input_ids"].cpu(), inputs["attention_mask"].cpu(), inputs["mm_token_type_ids"].cpu()
        b = len(requests)
        lengths = mask.sum(1).tolist()
        w = max(n + len(c) - 1 for n, c in zip(lengths, comps))
        ids_r = torch.full((b, w), self.pad_id, dtype=torch.long)
        mm_r = torch.zeros((b, w), dtype=torch.long)
        pos = np.zeros((3, b, w), np.int64)
        at = torch.zeros((b, t), dtype=torch.long)  # the slot predicting each completion token
        for i, (r, n, c) in enumerate(zip(requests, lengths, comps)):
            ids_r[i, :n] = ids[i, p - n :]
            mm_r[i, :n] = mm[i, p - n :]
            ids_r[i, n : n + len(c) - 1] = torch.tensor(c[:-1], dtype=torch.long)
            q = self._positions(r)
            pos[:, i, :n] = q
            pos[:, i, n : n + len(c) - 1] = int(q[0, -1]) + 1 + np.arange(len(c) - 1)
            at[i] = (n - 1 + torch.arange(t)).clamp(max=w - 1)
        dev = self.device
        outer = self.model.base_model.model
        out = outer.model(input_ids=ids_r.to(dev), attention_mask=None, mm_token_type_ids=mm_r.to(dev),
                          position_ids=torch.from_numpy(pos).to(dev), pixel_values=inputs["pixel_values"],
                          image_grid_thw=inputs["image_grid_thw"], use_cache=False)
        h = out.last_hidden_state
        h = h.gather(1, at.to(dev)[..., None].expand(-1, -1, h.shape[-1]))
        return outer.lm_head(h)

    def features(self, requests: list[PlannerRequest]) -> Tensor:
        """[B, hidden]: the last layer's hidden state at the last prompt token (what a value head reads)."""
        inputs, _ = self._batch(requests)
        out = self.model(**inputs, output_hidden_states=True, logits_to_keep=1, use_cache=False)
        return out.hidden_states[-1][:, -1].float()

    @property
    def feature_dim(self) -> int:
        cfg = self.model.base_model.model.config
        return int(getattr(cfg, "text_config", cfg).hidden_size)

    # ------------------------------------------------------------------ checkpoints

    def save(self, directory: str | Path) -> Path:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.model.save_pretrained(str(d / "adapter"), selected_adapters=["default"])
        write_planner_config(d, {"backend": "hf", "hf": asdict(self.cfg)})
        return d

    @classmethod
    def load(cls, directory: str | Path) -> "HFPlanner":
        d = Path(directory)
        cfg = HFConfig.from_dict(read_planner_config(d, "hf")["hf"])
        override = os.environ.get("ROBOSTEER_HF_MODEL")  # the base model moved (another machine)
        if override:
            cfg.model = override
        if not (d / "adapter").is_dir():
            raise ValueError(f"{d}: no adapter/ folder")
        return cls(cfg, adapter=d / "adapter")


__all__ = ["HFPlanner"]
