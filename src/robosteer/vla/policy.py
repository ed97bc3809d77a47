"""The frozen token-action policy: OpenVLA's shape, built from the parts the field uses, and its interface.

:class:`TinyVLAForActionPrediction` is the embedded default ("vla tiny"): a small patch encoder and projector
whose tokens sit after BOS, and transformers' ``LlamaForCausalLM`` as the language model, as in OpenVLA
("OpenVLA: An Open-Source Vision-Language-Action Model", section 3): the sequence is ``[BOS, image patches,
prompt text, action tokens]``, the prompt ``In: What action should the robot take to {instruction}?\\nOut:``
and each action dimension one token among the vocabulary's last 256 ids. It is a ``PreTrainedModel``, so a
folder holds ``config.json`` + ``model.safetensors`` beside the tokenizer and ``action_stats.json``.

:class:`VLAPolicy` is what the trainers and the evaluator use, for the tiny model and a real checkpoint alike:

* ``encode(frames, instructions)``: token ids ``[BOS, pad..., text]`` (padding sits between BOS and the text,
  so every row's last token is its last prompt token), the attention mask and pixel values;
* ``act(batch, sample, temperature, seeds, steps)``: ``D`` action tokens by KV-cached decoding, the raw actions they
  decode to (bin centres, un-normalised with the saved q01 / q99, gripper binarised) and their log-probs;
* ``logprobs(batch, tokens)``: the same log-probs teacher-forced, with gradient through an attached steering
  module only (every model weight is frozen).

Decoding is restricted to the 256 action ids (a token outside them decodes to no action), and sampling races
over counter-based noise of each episode's seed and the token's index (:mod:`robosteer.planners.noise`), so an
episode samples the same tokens alone or in any batch, on the CPU or a GPU.

``act`` runs one of two ways (``act_loop``):

* ``cache``: the model's ``forward`` over the prompt (image encoder, steering modules, transformers' KV cache),
  then once per further action token over transformers' growing cache;
* ``graph``: the same ``forward`` over static input buffers (:class:`PrefillGraph`), then the planners' decode
  loop over static KV buffers (:class:`robosteer.planners.hf.decode.DecodeLoop`), each replayed as a CUDA graph
  per batch bucket on a GPU, where a call of this small model is launch-bound (the same code runs eagerly on
  the CPU, where tests compare it with ``cache``); token choice stays outside the graphs;
* ``auto`` (the default): ``graph`` on CUDA for a model that says how it numbers positions (the embedded VLA
  counts the unmasked tokens before each one), ``cache`` otherwise.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from robosteer.errors import RobosteerError
from robosteer.hf_compat import cache_kwarg, output_cache
from robosteer.planners.graphs import GraphSteps, batch_bucket
from robosteer.planners.noise import exp_noise, race, row_keys, token_codes
from robosteer.vla.action_tokenizer import N_BINS, ActionStats, ActionTokenizer, binarize_gripper

PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
SPECIALS = ("<pad>", "<s>", "</s>", "<unk>")
MODEL_TYPE = "robosteer-tiny-vla"
ACT_LOOPS = ("auto", "graph", "cache")
EMPTY_PIECE = "\u2581"  # SentencePiece's word-boundary piece alone: OpenVLA's token 29871


def require_transformers() -> None:
    """One clear line when the ``vla`` extra (transformers, tokenizers) is not installed."""
    from importlib.util import find_spec

    if find_spec("transformers") is None or find_spec("tokenizers") is None:
        raise RobosteerError("the VLA lever needs transformers and tokenizers: `pip install -e '.[vla]'`")


def prompt_text(instruction: str) -> str:
    return PROMPT.format(instruction=instruction.strip().lower().rstrip("."))


def _words(instructions: list[str]) -> list[str]:
    import re

    out: list[str] = []
    texts = [PROMPT.replace("{instruction}", "")] + [s.lower() for s in instructions]
    for text in texts:
        for w in re.findall(r"\w+|[^\w\s]", text):
            if w not in out:
                out.append(w)
    return out


def build_tokenizer(instructions: list[str]):
    """A word-level tokenizer over the prompt and ``instructions`` (unknown words map to ``<unk>``), with
    ``<pad> <s> </s> <unk>`` first and 256 action tokens as the last ids, as OpenVLA keeps them."""
    require_transformers()
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words = [w for w in _words(instructions) if w not in SPECIALS]
    vocab = {t: i for i, t in enumerate(list(SPECIALS) + words + [f"<a{j:03d}>" for j in range(N_BINS)])}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Whitespace()])
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", bos_token="<s>", eos_token="</s>",
                                   unk_token="<unk>")


# ---------------------------------------------------------------------------------------------------- the model
def _config_classes():
    from transformers import LlamaConfig, PretrainedConfig

    class TinyVLAConfig(PretrainedConfig):
        model_type = MODEL_TYPE

        def __init__(self, text_config: dict | None = None, image_size: int = 128, patch_size: int = 16,
                     vision_width: int = 64, action_dim: int = 3, n_action_bins: int = N_BINS,
                     keypoints: int = 0, keypoint_anchor: int = -1, **kw: Any):
            self.text_config = dict(text_config or {})
            self.keypoints, self.keypoint_anchor = int(keypoints), int(keypoint_anchor)
            self.image_size, self.patch_size, self.vision_width = int(image_size), int(patch_size), int(vision_width)
            self.action_dim, self.n_action_bins = int(action_dim), int(n_action_bins)
            super().__init__(**kw)

        @property
        def llama(self) -> "LlamaConfig":
            return LlamaConfig(**self.text_config)

    return TinyVLAConfig


_CLASSES: dict[str, Any] = {}


def _with_coords(pixel_values: Tensor, size: int) -> Tensor:
    """The image with two coordinate channels (y, x in [-1, 1]) appended (CoordConv). Made per call: a buffer
    made in ``__init__`` is left uninitialised by ``from_pretrained``'s meta-device loading."""
    lin = torch.linspace(-1.0, 1.0, size, dtype=pixel_values.dtype, device=pixel_values.device)
    yx = torch.stack(torch.meshgrid(lin, lin, indexing="ij"))[None].expand(pixel_values.shape[0], -1, -1, -1)
    return torch.cat([pixel_values, yx], 1)


def tiny_classes() -> tuple[Any, Any]:
    """(TinyVLAConfig, TinyVLAForActionPrediction), built on first use so importing this module needs no
    transformers."""
    if _CLASSES:
        return _CLASSES["config"], _CLASSES["model"]
    require_transformers()
    from transformers import LlamaForCausalLM, PreTrainedModel

    TinyVLAConfig = _config_classes()

    class PatchEncoder(nn.Module):
        """A small convolutional backbone whose output grid is the patch tokens, as hybrid ViTs take theirs
        ("An Image is Worth 16x16 Words", section 3.1, "hybrid architecture"): ``log2(patch_size)`` stride-2
        convolutions over the image and two coordinate channels (CoordConv: "An intriguing failing of
        convolutional neural networks and the CoordConv solution"), then a learned position embedding and
        LayerNorm: ``[B, 3, S, S]`` -> ``[B, (S / patch)^2, width]``. A single linear patch embedding does not
        learn where the gripper is relative to a target from behaviour cloning at this scale; this does."""

        def __init__(self, cfg: Any):
            super().__init__()
            g = cfg.image_size // cfg.patch_size
            n = int(np.log2(cfg.patch_size))
            if 2 ** n != cfg.patch_size or n < 1:
                raise RobosteerError(f"the tiny VLA's patch_size must be a power of two, got {cfg.patch_size}")
            self.size = cfg.image_size
            widths = [5] + [32 if i < n // 2 else cfg.vision_width for i in range(n)]
            layers: list[nn.Module] = []
            for i in range(n):
                k = 4 if i == 0 else 3
                layers += [nn.Conv2d(widths[i], widths[i + 1], k, 2, 1), nn.GELU()]
            self.backbone = nn.Sequential(*layers)
            self.pos_embed = nn.Parameter(torch.randn(1, g * g, cfg.vision_width) * 0.02)
            self.norm = nn.LayerNorm(cfg.vision_width)

        def forward(self, pixel_values: Tensor) -> Tensor:
            x = self.backbone(_with_coords(pixel_values, self.size)).flatten(2).transpose(1, 2)
            return self.norm(x + self.pos_embed)

    class KeypointEncoder(nn.Module):
        """Spatial-softmax keypoints ("End-to-End Training of Deep Visuomotor Policies", section 4.1), the
        image encoder of many visuomotor policies: two stride-2 convolutions (with coordinate channels), a
        third at full width, a 1x1 convolution to ``keypoints`` feature maps, and per map the softmax-weighted
        mean image position (y, x) and the map's log-sum-exp (how present the feature is). Token ``j`` is a
        linear embedding of those three numbers plus a learned identity of keypoint ``j``: ``[B, 3, S, S]``
        -> ``[B, keypoints, width]``. With ``keypoint_anchor`` ``a >= 0`` each token also carries its offset
        from keypoint ``a`` (the gripper's, where the keypoints are supervised; scaled by ``REL_SCALE``), an
        egocentric view in which "how far is the named object from the gripper" is one token's value rather
        than a difference the small language model must learn to take."""

        REL_SCALE = 8.0  # a 6 px gripper step is ~0.05 in [-1, 1] coordinates

        def __init__(self, cfg: Any):
            super().__init__()
            self.size, w, k = cfg.image_size, cfg.vision_width, cfg.keypoints
            self.backbone = nn.Sequential(nn.Conv2d(5, 32, 4, 2, 1), nn.GELU(), nn.Conv2d(32, w, 3, 2, 1), nn.GELU(),
                                          nn.Conv2d(w, w, 3, 1, 1), nn.GELU(), nn.Conv2d(w, k, 1))
            self.anchor = int(getattr(cfg, "keypoint_anchor", -1))
            if self.anchor >= k:
                raise ValueError(f"keypoint_anchor {self.anchor} must be < keypoints {k}")
            self.embed = nn.Linear(5 if self.anchor >= 0 else 3, w)
            self.identity = nn.Parameter(torch.randn(1, k, w) * 0.02)
            self.norm = nn.LayerNorm(w)

        def keypoints(self, pixel_values: Tensor) -> Tensor:
            """``[B, keypoints, 3]``: each map's expected (y, x) in [-1, 1] and its log-sum-exp presence."""
            logits = self.backbone(_with_coords(pixel_values, self.size))  # [B, k, h, w]
            b, k, h, w = logits.shape
            flat = logits.flatten(2)
            att = torch.softmax(flat, -1).view(b, k, h, w)
            ys = torch.linspace(-1.0, 1.0, h, dtype=logits.dtype, device=logits.device)
            xs = torch.linspace(-1.0, 1.0, w, dtype=logits.dtype, device=logits.device)
            y = (att.sum(3) * ys).sum(2)
            x = (att.sum(2) * xs).sum(2)
            presence = torch.logsumexp(flat, -1) - float(np.log(h * w))
            return torch.stack([y, x, presence], -1)

        def forward(self, pixel_values: Tensor) -> Tensor:
            kp = self.keypoints(pixel_values)
            if self.anchor >= 0:
                rel = (kp[..., :2] - kp[:, self.anchor: self.anchor + 1, :2]) * self.REL_SCALE
                kp = torch.cat([kp, rel], -1)
            return self.norm(self.embed(kp) + self.identity)

    class TinyVLAForActionPrediction(PreTrainedModel):
        config_class = TinyVLAConfig
        base_model_prefix = "tiny_vla"
        _supports_sdpa = True
        main_input_name = "input_ids"
        positions_skip_padding = True  # a token's position counts the unmasked tokens before it (act_loop=graph)

        def __init__(self, config: Any):
            super().__init__(config)
            llama = config.llama
            llama._attn_implementation = "sdpa"
            self.vision_backbone = KeypointEncoder(config) if config.keypoints else PatchEncoder(config)
            self.projector = nn.Sequential(nn.Linear(config.vision_width, llama.hidden_size), nn.GELU(),
                                           nn.Linear(llama.hidden_size, llama.hidden_size))
            self.language_model = LlamaForCausalLM(llama)
            self.post_init()

        def _init_weights(self, module: nn.Module) -> None:
            """The language model's modules as Llama initialises them; the vision side with PyTorch's
            default (fan-in scaled) init, since a std of ``initializer_range`` through a stack of
            convolutions all but erases the image, and LayerNorm as the identity."""
            vision = [*self.vision_backbone.modules(), *self.projector.modules()]
            if isinstance(module, (nn.Conv2d, nn.Linear, nn.LayerNorm)) and any(module is m for m in vision):
                module.reset_parameters()
                return
            super()._init_weights(module)

        @property
        def num_patches(self) -> int:
            return self.config.keypoints or (self.config.image_size // self.config.patch_size) ** 2

        def get_input_embeddings(self) -> nn.Module:
            return self.language_model.get_input_embeddings()

        def forward(self, input_ids: Tensor, attention_mask: Tensor | None = None, pixel_values: Tensor | None = None,
                    cache: Any = None, use_cache: bool | None = None, logits_to_keep: int = 0, **kw: Any) -> Any:
            """Prefill (with ``pixel_values``): ``[BOS, patches, input_ids[:, 1:]]``; a decode step: the ids
            alone, ``attention_mask`` covering the cache and them. Positions count only unmasked tokens."""
            past = kw.pop("past_key_values", None)  # transformers hands a cache to custom models by this name
            cache = cache if cache is not None else past
            if attention_mask is None:
                attention_mask = torch.ones_like(input_ids)
            embeds = self.get_input_embeddings()(input_ids)
            if pixel_values is not None:
                patches = self.projector(self.vision_backbone(pixel_values.to(embeds.dtype)))
                embeds = torch.cat([embeds[:, :1], patches, embeds[:, 1:]], 1)
                ones = attention_mask.new_ones(attention_mask.shape[0], patches.shape[1])
                attention_mask = torch.cat([attention_mask[:, :1], ones, attention_mask[:, 1:]], 1)
            position_ids = (attention_mask.long().cumsum(-1) - 1).clamp(min=0)[:, -embeds.shape[1]:]
            lm = self.language_model
            return lm(inputs_embeds=embeds, attention_mask=attention_mask, position_ids=position_ids,
                      use_cache=use_cache, logits_to_keep=logits_to_keep, **{cache_kwarg(lm.forward): cache}, **kw)

    TinyVLAForActionPrediction.__module__ = __name__
    _CLASSES.update(config=TinyVLAConfig, model=TinyVLAForActionPrediction)
    return TinyVLAConfig, TinyVLAForActionPrediction


@dataclass(frozen=True)
class TinyVLASpec:
    """Sizes of the embedded VLA (defaults: 2 Llama layers of width 64, 4 heads, a 64 px image in 4 x 4 patches)."""

    hidden: int = 64
    layers: int = 2
    heads: int = 4
    image_size: int = 64
    patch_size: int = 16
    vision_width: int = 64
    action_dim: int = 3
    keypoints: int = 0  # 0: one token per image patch; else this many spatial-softmax keypoint tokens
    keypoint_anchor: int = -1  # >= 0: keypoint tokens also carry their offset from this keypoint
    init_range: float = 0.125  # std of the initial Llama weights: about 1 / sqrt(hidden); Llama's 0.02 (made for
    # widths of thousands) leaves attention uniform and the image's gradient ~100x below the text's at width 64


def build_tiny_vla(instructions: list[str], spec: TinyVLASpec = TinyVLASpec(), seed: int = 0) -> tuple[Any, Any]:
    """(model, tokenizer): a random-weight tiny VLA whose vocabulary covers ``instructions``."""
    cfg_cls, model_cls = tiny_classes()
    tok = build_tokenizer(instructions)
    text = dict(vocab_size=len(tok), hidden_size=spec.hidden, intermediate_size=4 * spec.hidden,
                num_hidden_layers=spec.layers, num_attention_heads=spec.heads, num_key_value_heads=spec.heads,
                max_position_embeddings=512, rms_norm_eps=1e-5, tie_word_embeddings=False,
                initializer_range=spec.init_range,
                bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id)
    cfg = cfg_cls(text_config=text, image_size=spec.image_size, patch_size=spec.patch_size,
                  vision_width=spec.vision_width, action_dim=spec.action_dim,
                  keypoints=spec.keypoints, keypoint_anchor=spec.keypoint_anchor, initializer_range=spec.init_range)
    torch.manual_seed(seed)
    return model_cls(cfg).eval(), tok


def action_vocab_size(config: Any, tokenizer: Any, embeddings: int) -> int:
    """The vocabulary size whose last 256 ids are the action tokens, by the checkpoint's own convention.

    OpenVLA's ``OpenVLAForActionPrediction`` pads its embedding table (32,064 rows for 32,000 tokens) and takes
    ``config.text_config.vocab_size - config.pad_to_multiple_of`` (its action ids are 31,744..31,999); a model
    without those fields uses its tokenizer's vocabulary (``vocab_size``: the real tokens, not the padding rows
    nor tokens added after them, OpenVLA's ``ActionTokenizer``). The embedding table must hold every one."""
    text = getattr(config, "text_config", None)
    pad = getattr(config, "pad_to_multiple_of", None)
    size = None
    if text is not None and pad:
        vocab = text.get("vocab_size") if isinstance(text, dict) else getattr(text, "vocab_size", None)
        size = int(vocab or 0) - int(pad)
    if not size or size <= 0:
        size = int(getattr(tokenizer, "vocab_size", 0) or 0) or int(embeddings)
    if size > embeddings:
        raise RobosteerError(f"the action ids end at the vocabulary's {size}th token, but the model embeds only "
                             f"{embeddings} ids")
    if size < N_BINS:
        raise RobosteerError(f"a vocabulary of {size} ids has no room for {N_BINS} action tokens")
    return size


# ---------------------------------------------------------------------------------------------------- the interface
def _steering_key(model: Any) -> tuple:
    """What steers the model now: the hooks on its input embeddings (a soft prompt) and the attention prefixes
    attached. A graph captured with a module attached replays it, so this keys every graph of ``act``."""
    from robosteer.vla.prefix import attached_prefixes

    return tuple(model.get_input_embeddings()._forward_hooks), tuple(id(p) for p in attached_prefixes())


class PrefillGraph(GraphSteps):
    """The prefill of ``act_loop=graph``: the model's own ``forward`` over static input buffers (ids, mask and
    pixels of a batch bucket), replayed as a CUDA graph per (bucket, prompt length, steering) on a GPU
    (transformers builds its masks without reading the device while a graph is captured). Rows past the batch
    copy row 0. Elsewhere the same call runs eagerly."""

    name = "vla prefill graph"

    def __init__(self, model: Any):
        super().__init__(use_graph=True)
        self.model = model

    def _step(self, st: dict[str, Any]) -> None:
        out = self.model(input_ids=st["ids"], attention_mask=st["mask"], pixel_values=st["px"], use_cache=True,
                         logits_to_keep=1)
        st["logits"], st["cache"] = out.logits[:, -1], output_cache(out)

    def __call__(self, batch: "Batch", variant: tuple) -> tuple[Tensor, Any]:
        """(last-position logits ``[B, V]``, the KV cache of the bucket's rows) of ``batch``'s prompts."""
        ids, mask, px = batch.input_ids, batch.attention_mask, batch.pixel_values
        n, t = ids.shape
        b = batch_bucket(n)
        lm = getattr(self.model, "language_model", self.model).config
        width = t + int(getattr(self.model, "num_patches", 0))
        kv = 2 * lm.num_hidden_layers * b * width * lm.hidden_size * px.element_size()  # at most this
        st = self._keep_state((b, t, tuple(px.shape[1:]), px.dtype, variant), kv + b * px[0].nbytes,
                              lambda: {"ids": ids.new_zeros((b, t)), "mask": mask.new_zeros((b, t)),
                                       "px": px.new_zeros((b,) + tuple(px.shape[1:]))})
        for name, x in (("ids", ids), ("mask", mask), ("px", px)):
            st[name][:n].copy_(x)
            st[name][n:].copy_(x[:1].expand((b - n,) + tuple(x.shape[1:])))
        self.run(st, self.graphed(st))
        return st["logits"][:n], st["cache"]


class _ActionPick:
    """Each decode step's choice among the 256 action ids (greedy, or a race over the row's counter noise), its
    log-prob, and the id fed to the next step; the ``d``-th call chooses dimension ``d``."""

    def __init__(self, policy: "VLAPolicy", b: int, sample: bool, temperature: float, seeds: list[int] | None,
                 steps: Any):
        self.policy, self.sample, self.temperature = policy, sample, temperature
        self.tokens: list[Tensor] = []
        self.logps: list[Tensor] = []
        if sample:  # every dimension's noise in one pass: index t * D + d of row i is row i * D + d here
            d, dev = policy.action_dim, policy.device
            base = (np.zeros(b, np.int64) if steps is None else np.asarray(steps, np.int64)) * d
            index = torch.from_numpy((base[:, None] + np.arange(d)).reshape(-1)).to(dev)
            keys = row_keys(seeds, dev).repeat_interleave(d)
            self.noise = exp_noise(keys, index, token_codes(N_BINS, dev)).view(b, d, N_BINS)

    def __call__(self, logits: Tensor) -> Tensor:
        lp = self.policy._action_logp(logits, self.temperature)
        if self.sample:
            choice = race(lp.exp(), self.noise[:, len(self.tokens)])
        else:
            choice = lp.argmax(-1)
        self.logps.append(lp.gather(1, choice[:, None])[:, 0])
        tok = choice + self.policy.actions.first_id
        self.tokens.append(tok)
        return tok


@dataclass
class Batch:
    input_ids: Tensor  # [B, T] BOS, padding, prompt text
    attention_mask: Tensor  # [B, T]
    pixel_values: Tensor  # [B, 3, H, W]

    def rows(self, idx: Tensor) -> "Batch":
        return Batch(self.input_ids[idx], self.attention_mask[idx], self.pixel_values[idx])


class VLAPolicy:
    """A frozen token-action VLA with its tokenizer and action statistics (see the module docstring)."""

    def __init__(self, model: Any, tokenizer: Any, stats: ActionStats, device: str | torch.device = "cpu",
                 processor: Any = None, act_loop: str = "auto"):
        if act_loop not in ACT_LOOPS:
            raise RobosteerError(f"unknown act loop {act_loop!r}; choose {', '.join(ACT_LOOPS)}")
        self.processor = processor  # a checkpoint's own image processor (None: the embedded preprocessing)
        self.model = model.to(device).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.tokenizer = tokenizer
        self.stats = stats
        self.device = torch.device(device)
        cfg = model.config
        self.action_dim = int(getattr(cfg, "action_dim", stats.dim))
        if stats.dim != self.action_dim:
            raise RobosteerError(f"action statistics of {stats.dim} dimensions for a policy acting in {self.action_dim}")
        self.actions = ActionTokenizer(action_vocab_size(cfg, tokenizer, model.get_input_embeddings().num_embeddings))
        self.bos_id, self.pad_id = int(tokenizer.bos_token_id), int(tokenizer.pad_token_id)
        self.image_size = int(getattr(cfg, "image_size", 224))
        self._ids: dict[str, list[int]] = {}
        # OpenVLA's predict_action ends every prompt with SentencePiece's empty piece "▁" (id 29871 in its Llama
        # tokenizer) when the text does not, as in training; a tokenizer without that piece (the embedded one)
        # adds nothing
        vocab = tokenizer.get_vocab() if hasattr(tokenizer, "get_vocab") else {}
        self.empty_piece: int | None = vocab.get(EMPTY_PIECE)
        graphable = bool(getattr(model, "positions_skip_padding", False)) and hasattr(model, "language_model")
        if act_loop == "graph" and not graphable:
            raise RobosteerError(f"act_loop=graph needs a model that says how it numbers positions (the embedded "
                                 f"VLA does); {type(model).__name__} acts with act_loop=cache")
        self.act_loop = act_loop if act_loop != "auto" else ("graph" if graphable and self.device.type == "cuda"
                                                             else "cache")
        self._loop: Any = None  # the decode loop of act_loop=graph (built on first use)
        self._prefill: Any = None  # ... and its prefill

    # ------------------------------------------------------------ save / load
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.model.save_pretrained(path)
        self.tokenizer.save_pretrained(path)
        if self.processor is not None:
            self.processor.save_pretrained(path)
        self.stats.save(path)
        return path

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", trust_remote_code: bool = False,
             unnorm_key: str | None = None, prefer_keys: tuple[str, ...] = (), act_loop: str = "auto") -> "VLAPolicy":
        """A policy folder: the tiny VLA, or (``trust_remote_code``) a checkpoint shipping its own modeling code;
        ``unnorm_key``: which dataset's action statistics an OpenVLA-style folder is un-normalised with (left
        out: the first of ``prefer_keys`` it has, else its only one; see :meth:`ActionStats.load`)."""
        path = Path(path)
        if not (path / "config.json").is_file():
            raise RobosteerError(f"{path} is not a policy folder (no config.json); make one with `robosteer vla bc`")
        stats = ActionStats.load(path, unnorm_key, prefer_keys)
        require_transformers()
        model_type = json.loads((path / "config.json").read_text()).get("model_type")
        from transformers import AutoTokenizer
        from transformers.utils import logging as hf_logging

        hf_logging.set_verbosity_error()
        hf_logging.disable_progress_bar()  # no per-load weight bar on stderr
        from robosteer.vla.remote import load_image_processor, load_part, load_remote_model

        processor = None
        if model_type == MODEL_TYPE:
            _, model_cls = tiny_classes()
            model = model_cls.from_pretrained(path)
        else:
            model = load_remote_model(path, trust_remote_code)
            if (path / "preprocessor_config.json").is_file():
                processor = load_image_processor(path, trust_remote_code)
        tok = load_part(AutoTokenizer, "tokenizer", path, trust_remote_code)
        return cls(model, tok, stats, device, processor, act_loop)

    # ------------------------------------------------------------ inputs
    def prompt_ids(self, instruction: str) -> list[int]:
        """``[BOS, text...]`` of the OpenVLA prompt for ``instruction``, ending with the empty piece where the
        tokenizer has one (OpenVLA's convention; cached per instruction)."""
        ids = self._ids.get(instruction)
        if ids is None:
            ids = [self.bos_id] + list(self.tokenizer(prompt_text(instruction), add_special_tokens=False)["input_ids"])
            if self.empty_piece is not None and ids[-1] != self.empty_piece:
                ids.append(self.empty_piece)
            self._ids[instruction] = ids
        return ids

    def pixels(self, frames: np.ndarray) -> Tensor:
        """uint8 ``[B, H, W, 3]`` -> the model's pixel values: the checkpoint's own image processor where the
        folder ships one, else float ``[B, 3, S, S]`` in [-1, 1], area-averaged to the model's size ``S`` (``H`` a
        multiple of it; summed as integers straight from a strided view, no copy first, on the policy's device)."""
        if self.processor is not None:
            out = self.processor(images=list(np.asarray(frames)), return_tensors="pt")
            return out["pixel_values"].to(self.device)
        frames = np.asarray(frames)
        if any(st < 0 for st in frames.strides):  # a flipped view (LIBERO's rotated frame): torch needs a copy
            frames = np.ascontiguousarray(frames)
        x = torch.from_numpy(frames)
        k = x.shape[1] // self.image_size
        if x.shape[1] % self.image_size or x.shape[1] != x.shape[2]:
            raise RobosteerError(f"frames of {x.shape[1]}x{x.shape[2]} px for a policy that reads {self.image_size} px")
        if self.device.type != "cpu":  # a GPU sums the blocks: the upload is the uint8 frames, the same integers
            x = x.to(self.device)
        if k > 1:  # strided adds read the env's frames (themselves strided views) without a copy first
            acc = torch.zeros((x.shape[0], self.image_size, self.image_size, 3), dtype=torch.int32, device=x.device)
            for dy in range(k):
                for dx in range(k):
                    acc += x[:, dy::k, dx::k]
            y = acc.to(self.device).permute(0, 3, 1, 2).float().div_(127.5 * k * k)
        else:
            y = x.to(self.device).permute(0, 3, 1, 2).float().div_(127.5)
        return y.sub_(1.0)

    def encode(self, frames: np.ndarray, instructions: list[str]) -> Batch:
        seqs = [self.prompt_ids(s) for s in instructions]
        t = max(len(s) for s in seqs)
        ids = np.full((len(seqs), t), self.pad_id, np.int64)
        mask = np.zeros((len(seqs), t), np.int64)
        for i, s in enumerate(seqs):
            ids[i, 0], ids[i, t - len(s) + 1:] = s[0], s[1:]
            mask[i, 0], mask[i, t - len(s) + 1:] = 1, 1
        return Batch(torch.from_numpy(ids).to(self.device), torch.from_numpy(mask).to(self.device),
                     self.pixels(frames))

    def _action_logp(self, logits: Tensor, temperature: float) -> Tensor:
        """log-probs over the 256 action ids (ordered by id) at ``temperature`` (1 when 0: greedy)."""
        lo = self.actions.first_id
        z = logits[..., lo: lo + N_BINS].float()
        return torch.log_softmax(z / (temperature if temperature > 0 else 1.0), -1)

    # ------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, batch: Batch, sample: bool = True, temperature: float = 1.0, seeds: list[int] | None = None,
            steps: "np.ndarray | list[int] | None" = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(raw actions [B, D], tokens [B, D], log-probs [B, D]) for one control step. Sampling: one seed per row
        and each row's control step (``steps``, default 0); dimension ``d`` of step ``t`` races over the noise of
        (seed, ``t * D + d``) (:mod:`robosteer.planners.noise`). The tokens stay on the device until the last
        one is chosen (one copy to the host a call)."""
        b = batch.input_ids.shape[0]
        if sample and (seeds is None or len(seeds) != b):
            raise RobosteerError("sampling needs one seed per row")
        pick = _ActionPick(self, b, sample, temperature, seeds, steps)
        mask = torch.cat([batch.attention_mask[:, :1], batch.attention_mask.new_ones(b, self._n_patches()),
                          batch.attention_mask[:, 1:]], 1)
        if self.act_loop == "graph":
            key = _steering_key(self.model)
            if self._prefill is None:
                self._prefill = PrefillGraph(self.model)
            logits, past = self._prefill(batch, key)
            tok = pick(logits)
            if self.action_dim > 1:
                loop = self._decode_loop()
                loop.variant = key
                # the first action token's position: the unmasked tokens before it (positions_skip_padding)
                loop.prepare(tok, mask, past, torch.arange(b, device=self.device), mask.sum(1), self.action_dim - 1)
                loop.decode(pick, [])
        else:
            out = self.model(input_ids=batch.input_ids, attention_mask=batch.attention_mask,
                             pixel_values=batch.pixel_values, use_cache=True, logits_to_keep=1)
            tok, past = pick(out.logits[:, -1]), output_cache(out)
            for _ in range(self.action_dim - 1):
                mask = torch.cat([mask, mask.new_ones(b, 1)], 1)
                out = self.model(input_ids=tok[:, None], attention_mask=mask, past_key_values=past, use_cache=True)
                tok, past = pick(out.logits[:, -1]), output_cache(out)
        tokens = torch.stack(pick.tokens, 1).cpu().numpy()
        logps = torch.stack(pick.logps, 1).double().cpu().numpy()
        return self.decode(tokens), tokens, logps

    def _decode_loop(self) -> Any:
        """The static-buffer decode loop of ``act_loop=graph`` over the language model's decoder layers."""
        if self._loop is None:
            from robosteer.planners.hf.decode import DecodeLoop

            lm = self.model.language_model
            self._loop = DecodeLoop(self.model, lm.model, lm.lm_head, use_graph=True, rope_axes=1)
            self._loop.name = "vla act_loop=graph"
        return self._loop

    def _n_patches(self) -> int:
        n = getattr(self.model, "num_patches", None)
        if n is None:
            raise RobosteerError(f"{type(self.model).__name__} does not say how many image patches it inserts")
        return int(n)

    def decode(self, tokens: np.ndarray) -> np.ndarray:
        """Action tokens [B, D] -> raw simulator actions: bin centres, un-normalised, gripper binarised."""
        a = self.stats.unnormalize(self.actions.decode(tokens))
        return binarize_gripper(a)

    def logprobs(self, batch: Batch, tokens: Tensor, temperature: float = 1.0) -> Tensor:
        """Teacher-forced ``[B, D]`` log-probs of ``tokens`` [B, D] (gradient through steering modules only)."""
        ids = torch.cat([batch.input_ids, tokens[:, :-1].to(batch.input_ids)], 1)
        mask = torch.cat([batch.attention_mask, batch.attention_mask.new_ones(tokens.shape[0], tokens.shape[1] - 1)], 1)
        out = self.model(input_ids=ids, attention_mask=mask, pixel_values=batch.pixel_values,
                         logits_to_keep=self.action_dim)
        lp = self._action_logp(out.logits[:, -self.action_dim:], temperature)
        return lp.gather(2, (tokens - self.actions.first_id).clamp(0, N_BINS - 1).to(lp.device)[..., None])[..., 0]

    def action_tokens(self, actions: np.ndarray) -> np.ndarray:
        """Raw expert actions [B, D] (gripper in {-1, 1}) -> the tokens that decode to them (for BC)."""
        a = np.array(actions, dtype=np.float64, copy=True)
        a[..., -1] = (a[..., -1] > 0).astype(np.float64)  # gripper: OpenVLA's [0, 1] (1 closes)
        return self.actions.encode(self.stats.normalize(a))


__all__ = ["ACT_LOOPS", "Batch", "MODEL_TYPE", "PROMPT", "TinyVLASpec", "VLAPolicy", "build_tiny_vla", "build_tokenizer",
           "prompt_text", "require_transformers", "tiny_classes"]
