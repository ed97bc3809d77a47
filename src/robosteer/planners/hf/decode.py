"""robosteer's own decode loop for the ``hf`` backend (``HFConfig.decode="graph"``).

transformers' ``generate`` spends most of a decode step on the host: about 60-75 ms a token for a 4B Qwen-VL
model on an H100, against about 5 ms of GPU work (docs/hf-backend.md). This loop removes that cost:

* the prompt but its last token is prefilled by the model's own ``forward`` (vision tower, M-RoPE, DeepStack
  and the vision cache all as before), and its KV cache is copied into a **static** buffer of fixed shape
  ``[B, kv_heads, L, head_dim]`` per layer;
* one decode step (embedding, every decoder layer, final norm, ``lm_head``) calls the model's own modules
  (the peft LoRA wrappers included) with a cache object that writes into those buffers at a position held in
  a device tensor, an additive mask of fixed shape ``[B, 1, 1, L]`` and explicit text positions; attention
  reads grouped KV heads without copying them (:func:`gqa_decode_attention`);
* on CUDA that step is captured once as a CUDA graph and replayed for every token: a replay costs the host a
  few microseconds whatever the number of layers and LoRA modules. Elsewhere the same step runs eagerly.

Positions follow the Qwen-VL rule: the last prompt token is text, so its three M-RoPE components are equal
(taken from the model's ``get_rope_index``, see :func:`rope_positions`) and every generated token adds one. A
language model with plain RoPE (``rope_axes=1``: Llama, the language model of OpenVLA and of the embedded VLA,
:mod:`robosteer.vla.policy`) takes one position per row the same way. Step 0 feeds that last prompt
token; step t feeds the token chosen at step t-1. Token choice (greedy / seeded sampling / log-probabilities)
is the same :class:`~robosteer.planners.hf.sampling._Pick` the ``generate`` path uses, outside the graph.

The graph reads the parameters by address, so optimizer steps (in place) are seen by later replays; it is
recaptured when the batch shape or the adapter state changes. Tests compare tokens and log-probabilities with
transformers' ``generate`` (CPU, float32) on tiny Qwen2.5-VL and Qwen3-VL models.
"""

from __future__ import annotations

import contextlib
import inspect
from typing import Any, Callable, Iterator

import torch
import torch.nn.functional as F
from torch import Tensor

from robosteer.errors import RobosteerError
from robosteer.hf_compat import cache_kwarg
from robosteer.planners.base import PlannerRequest
from robosteer.planners.graphs import GraphSteps, batch_bucket
from robosteer.planners.hf.compile import _compile_forwards, _swapped_forwards


class StaticKV:
    """A minimal transformers ``Cache``: each layer's keys and values live in fixed buffers
    ``[B, kv_heads, L, head_dim]``; ``update`` writes the new step at index ``pos`` (a 1-element device tensor,
    so a captured graph sees it move) and returns the whole buffers (the mask hides what is not written)."""

    is_compileable = True

    def __init__(self, n_layers: int, shape: tuple[int, int, int, int], dtype: torch.dtype, device: torch.device):
        self.keys = [torch.zeros(shape, dtype=dtype, device=device) for _ in range(n_layers)]
        self.values = [torch.zeros(shape, dtype=dtype, device=device) for _ in range(n_layers)]
        self.pos = torch.zeros(1, dtype=torch.long, device=device)

    def update(self, key_states: Tensor, value_states: Tensor, layer_idx: int, *args: Any, **kwargs: Any):
        k, v = self.keys[layer_idx], self.values[layer_idx]
        k.index_copy_(2, self.pos, key_states.to(k.dtype))
        v.index_copy_(2, self.pos, value_states.to(v.dtype))
        return k, v

    def get_seq_length(self, layer_idx: int = 0) -> int:  # pragma: no cover - not called inside a layer
        return int(self.pos.item())


@contextlib.contextmanager
def gqa_decode_attention() -> Iterator[None]:
    """transformers' ``sdpa`` attention, but a one-token query with grouped KV heads reads the KV cache once.

    With a mask, transformers copies every KV head ``heads / kv_heads`` times (``repeat_kv``) before calling
    SDPA: per decode step and layer that writes and reads 4x the whole cache for Qwen3-VL-4B (32 / 8 heads),
    which made a batch-64 step cost 95 ms. For a single query position the query heads of a group can be laid
    out as that group's query rows instead (``[B, kv_heads, group, d]``): the same scores, mask and output,
    exactly. Other shapes go to the original function."""
    from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS as fns

    local = fns._local_mapping
    had, before = "sdpa" in local, local.get("sdpa")
    base = fns["sdpa"]

    def attention(module: Any, query: Tensor, key: Tensor, value: Tensor, attention_mask: Tensor | None,
                  dropout: float = 0.0, scaling: float | None = None, **kwargs: Any):
        b, h, q_len, d = query.shape
        kvh = key.shape[1]
        if q_len != 1 or h == kvh or h % kvh or dropout:
            return base(module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, **kwargs)
        out = F.scaled_dot_product_attention(query.reshape(b, kvh, h // kvh, d), key, value,
                                             attn_mask=attention_mask, scale=scaling)
        return out.reshape(b, h, 1, d).transpose(1, 2).contiguous(), None

    fns["sdpa"] = attention
    try:
        yield
    finally:
        if had:
            local["sdpa"] = before
        else:
            local.pop("sdpa", None)


def _layer_kv(cache: Any, i: int) -> tuple[Tensor, Tensor]:
    """Layer ``i``'s keys and values of a transformers ``DynamicCache`` (5.x layout, or the older lists)."""
    if hasattr(cache, "layers"):
        return cache.layers[i].keys, cache.layers[i].values
    return cache.key_cache[i], cache.value_cache[i]


def _active_adapters(model: Any) -> tuple[str, ...]:
    """The adapters a model runs with: peft's ``active_adapters`` property; a transformers model without peft
    (whose ``active_adapters`` is a method that fails when no adapter is loaded) has none."""
    act = getattr(model, "active_adapters", None)
    if callable(act):
        if not getattr(model, "_hf_peft_config_loaded", False):
            return ()
        act = act()
    return tuple(sorted(act or []))


class DecodeLoop(GraphSteps):
    """Greedy / sampled decoding of a batch over a static KV cache, CUDA-graph captured on CUDA.

    ``prepare(last_tokens, prefix_mask, cache, rows, positions, max_new)`` then ``decode(pick, eos)``:

    * ``last_tokens``: ``[B]`` each request's last prompt token (fed at step 0);
    * ``cache``: the prefill cache, ``W`` slots wide, of every prompt but its last token for ``U <= B``
      distinct prompts, laid out left-padded (``W = P - 1``) or right-padded (each prompt from slot 0);
    * ``prefix_mask``: ``[B, W]`` which of those slots hold prompt tokens (1) and which padding (0), per request;
    * ``rows``: ``[B]`` which of the ``U`` cache rows each request reads (``arange(B)`` without sharing);
    * ``positions``: ``[B]`` the position of each row's last prompt token (its M-RoPE components are equal;
      ``rope_axes`` is 3 for M-RoPE, 1 for a model with one position per token);
    * ``pick``: called with the float logits ``[B, V]`` of each step, returns the chosen ids ``[B]``.

    The buffers (and the graph) are built for :func:`batch_bucket` ``(B)`` rows; the rows past ``B`` copy row 0
    and are never passed to ``pick``.
    """

    name = "hf decode=graph"

    def __init__(self, model: Any, language_model: Any, lm_head: Any, use_graph: bool, rope_axes: int = 3):
        self.model, self.lm, self.lm_head = model, language_model, lm_head
        self.rope_axes = int(rope_axes)  # the rotary embedding's position_ids: [3, B, 1] (M-RoPE) or [B, 1]
        self.layers = list(language_model.layers)
        cfg = language_model.config
        if getattr(cfg, "use_sliding_window", False):
            raise RobosteerError("hf decode=graph: sliding-window attention is not supported; use decode=hf")
        self.kv_heads = int(getattr(cfg, "num_key_value_heads", cfg.num_attention_heads))
        self.head_dim = int(getattr(cfg, "head_dim", None) or cfg.hidden_size // cfg.num_attention_heads)
        self.cache_kw = cache_kwarg(self.layers[0].forward)
        self._lora = [m for m in model.modules() if hasattr(m, "lora_A")]  # their adapter state keys a graph
        super().__init__(use_graph)
        self.variant: tuple = ()  # what step_context makes of a step (e.g. compiled or not): part of a graph's key
        self.check_every = 4  # decode steps between checks whether every row has ended

    # ------------------------------------------------------------------ one step
    def _step(self, st: dict[str, Any]) -> Tensor:
        h = self.lm.embed_tokens(st["tok"][:, None])
        pe = self.lm.rotary_emb(h, st["pos"])
        with gqa_decode_attention():
            for layer in self.layers:
                out = layer(h, attention_mask=st["mask"], position_ids=None, position_embeddings=pe,
                            **{self.cache_kw: st["kv"]})
                h = out[0] if isinstance(out, tuple) else out
        h = self.lm.norm(h)
        st["logits"] = self.lm_head(h[:, -1]).float()
        return st["logits"]

    def _buffers(self, b: int, need: int, dtype: torch.dtype, device: torch.device, ident: tuple) -> dict[str, Any]:
        """The static buffers (and graph) for ``b`` rows and at least ``need`` cache slots: a kept state of the
        same rows and identity whose length is at least ``need`` and at most a quarter (and 64 slots) more is
        reused (the mask hides its extra slots; their cost is reading them); otherwise a new one of ``need``
        slots is built, and the least recently used states are dropped until the kept ones fit
        ``keep_bytes``. A rollout's calls cycle through a few batch buckets and prompt lengths, so after the
        first of each they replay a graph instead of capturing one."""
        slack = max(need // 4, 64)
        fits = [k for k in self._states if k[0] == b and k[2:] == ident and need <= k[1] <= need + slack]
        if fits:
            return self._reuse(min(fits, key=lambda k: k[1]))
        size = 2 * len(self.layers) * b * self.kv_heads * need * self.head_dim * torch.empty((), dtype=dtype).element_size()
        return self._keep_state((b, need) + ident, size, lambda: {
            "kv": StaticKV(len(self.layers), (b, self.kv_heads, need, self.head_dim), dtype, device),
            "tok": torch.zeros(b, dtype=torch.long, device=device),
            "pos": torch.zeros((3, b, 1) if self.rope_axes == 3 else (b, 1), dtype=torch.long, device=device),
            "mask": torch.zeros((b, 1, 1, need), dtype=dtype, device=device)})

    # ------------------------------------------------------------------ the loop
    @torch.no_grad()
    def prepare(self, last_tokens: Tensor, prefix_mask: Tensor, cache: Any, rows: Tensor, positions: Tensor,
                max_new: int) -> None:
        """Copy the prefill ``cache`` (fanned out by ``rows``) into the static buffers and set step 0's inputs.
        The caller may drop ``cache`` afterwards."""
        n, w = prefix_mask.shape
        b = batch_bucket(n)
        if b > n:  # padded to a bucket so a rollout's shrinking batches reuse a few graphs; extra rows copy row 0
            extra = b - n
            last_tokens = torch.cat([last_tokens, last_tokens[:1].expand(extra)])
            prefix_mask = torch.cat([prefix_mask, prefix_mask[:1].expand(extra, -1)])
            rows = torch.cat([rows, rows[:1].expand(extra)])
            positions = torch.cat([positions, positions[:1].expand(extra)])
        device = last_tokens.device
        dtype = _layer_kv(cache, 0)[0].dtype
        length = -(-(w + 1 + max_new) // 64) * 64  # rounded up: one graph serves prompts of similar length
        adapters = _active_adapters(self.model)
        disabled = any(getattr(m, "disable_adapters", False) for m in self._lora)
        lora_dtypes = tuple(sorted({str(p.dtype) for m in self._lora[:1] for p in m.parameters()}))
        # which storage the first adapted layer's base weight reads (its own, or a merged rollout copy)
        weights = tuple(m.base_layer.weight.data_ptr() for m in self._lora[:1] if hasattr(m, "base_layer"))
        st = self._buffers(b, length, dtype, device,
                           (dtype, str(device), adapters, disabled, lora_dtypes, weights, self.variant))
        kv: StaticKV = st["kv"]
        length = st["kv"].keys[0].shape[2]  # a reused state may be longer than this call needs
        rows = rows.to(device)
        for i in range(len(self.layers)):
            k, v = _layer_kv(cache, i)
            kv.keys[i][:, :, :w].copy_(k.index_select(0, rows))
            kv.values[i][:, :, :w].copy_(v.index_select(0, rows))
            kv.keys[i][:, :, w:].zero_()
            kv.values[i][:, :, w:].zero_()
        neg = torch.finfo(dtype).min
        mask = torch.full((b, length), neg, dtype=dtype, device=device)
        mask[:, :w] = torch.where(prefix_mask.to(device).bool(), 0.0, neg).to(dtype)
        mask[:, w] = 0.0  # step 0 writes the last prompt token here
        st["mask"].copy_(mask[:, None, None, :])
        st["pos"].copy_(positions.to(device).view(1, b, 1).expand(3, b, 1) if self.rope_axes == 3
                        else positions.to(device).view(b, 1))
        st["tok"].copy_(last_tokens)
        kv.pos.fill_(w)
        st["steps_left"] = max_new
        st["rows_used"] = n

    @torch.no_grad()
    def decode(self, pick: Callable[[Tensor], Tensor], eos: list[int]) -> int:
        """Run the steps :meth:`prepare` set up; ``pick(logits [B, V] float) -> ids [B]`` chooses each token.
        Stops when every row has emitted an ``eos`` id (checked every ``check_every`` steps: up to that many - 1
        steps more than ``generate`` runs, whose tokens follow every row's end and are cut off by the caller);
        returns the steps run."""
        st = self._state
        if st is None or "steps_left" not in st:
            raise RuntimeError("DecodeLoop.decode before prepare")
        kv: StaticKV = st["kv"]
        device = st["tok"].device
        use_graph = self.graphed(st)
        eos_t = torch.tensor(eos, dtype=torch.long, device=device)
        n = st["rows_used"]  # the requests' rows; any after them only pad the batch to its bucket
        done = torch.zeros(n, dtype=torch.bool, device=device)
        max_new, steps = st.pop("steps_left"), 0
        for t in range(max_new):
            self.run(st, use_graph)
            logits = st["logits"]
            nxt = pick(logits[:n])
            steps += 1
            done |= torch.isin(nxt, eos_t)
            # reading ``done`` waits for the GPU; every few steps only, so the host queues the next replay and
            # token choice while the GPU runs this one (a row's tokens after its end token are cut off later)
            if t + 1 == max_new or ((t + 1) % self.check_every == 0 and bool(done.all())):
                break
            st["tok"][:n].copy_(nxt)
            st["pos"].add_(1)
            kv.pos.add_(1)
            st["mask"].index_fill_(3, kv.pos, 0.0)
        return steps


def rope_positions(inner: Any, ids: list[int], image_token_id: int, grids: list[tuple[int, int, int]]) -> Any:
    """``[3, L]`` (numpy int64) M-RoPE positions of one unpadded prompt, by the model's own ``get_rope_index``
    run on CPU tensors (it loops over images with host syncs: cheap here, slow on a GPU batch)."""
    fn = inner.get_rope_index
    params = inspect.signature(fn).parameters
    t = torch.tensor([ids], dtype=torch.long)
    kw: dict[str, Any] = {"image_grid_thw": torch.tensor(grids, dtype=torch.long) if grids else None,
                          "attention_mask": torch.ones_like(t)}
    if "mm_token_type_ids" in params:
        kw["mm_token_type_ids"] = (t == image_token_id).long()
    pos, _ = fn(t, **kw)
    return pos[:, 0].cpu().numpy().astype("int64")


class DecodeMixin:
    """The decode-loop half of :class:`~robosteer.planners.hf.planner.HFPlanner` (``decode=graph``)."""

    @contextlib.contextmanager
    def _compiled_decode(self):
        """Within (``cfg.compile_decode``): the language model's decoder layers run ``torch.compile``d forwards
        of their own (static shapes: one compilation per decode batch bucket and cache length), so the decode
        step's CUDA graph captures fused kernels instead of each layer's dozens of small ones."""
        if self.cfg.compile_decode == "none":
            yield
            return
        if getattr(self, "_decode_pairs", None) is None:
            layers = list(self.model.base_model.model.model.language_model.layers)
            self._decode_pairs = _compile_forwards(layers, self.cfg.compile_decode, False)
        with _swapped_forwards(self._decode_pairs):
            yield

    def _decode_loop(self) -> Any:
        """The CUDA-graph decode loop (built on first use)."""
        loop = getattr(self, "_loop", None)
        if loop is None:
            outer = self.model.base_model.model
            loop = self._loop = DecodeLoop(self.model, outer.model.language_model, outer.lm_head, use_graph=True)
            loop.step_context = self._compiled_decode
        return loop

    def _generate_graph(self, requests: list[PlannerRequest], sample: bool, pick: Any) -> None:
        index = self._distinct(requests, share=self.cfg.share_prefix and sample)
        inputs, cache, prefix, last = self._prefill(requests, index, self.cfg.padding)
        sel = torch.tensor(index, device=self.device)
        positions = last.to(self.device)[sel]
        loop = self._decode_loop()
        loop.keep_bytes = int(self.cfg.decode_cache_gib * 2**30)
        loop.variant = (self.cfg.compile_decode,)  # a graph captured under one setting is not replayed under another
        loop.prepare(inputs["input_ids"][sel, -1], prefix[sel], cache, sel, positions, self.cfg.max_new_tokens)
        del cache
        loop.decode(pick.choose, self.eos_ids)


__all__ = ["DecodeLoop", "DecodeMixin", "StaticKV", "batch_bucket", "gqa_decode_attention", "rope_positions"]
