"""Tiny real Qwen-VL checkpoints with random weights, for tests and first contact without a download.

:func:`build_tiny_model` writes a folder that loads exactly like a hub checkpoint through ``from_pretrained``:
``config.json`` + ``model.safetensors`` (a Qwen2.5-VL or Qwen3-VL built from a small config), a byte-level
BPE tokenizer trained here on the planner's own vocabulary (system text, task instructions, output contract)
with Qwen's chat-template special tokens, a Qwen-style chat template, and ``preprocessor_config.json``.

CLI: ``robosteer hf tiny-model --arch qwen3-vl --out models/tiny-qwen3-vl``.
"""

from __future__ import annotations

import json
from pathlib import Path

ARCHS = ("qwen2.5-vl", "qwen3-vl")
SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
            "<|image_pad|>", "<|video_pad|>"]

# Qwen's chat layout: one <|vision_start|><|image_pad|><|vision_end|> per image (the planner expands the pad
# to the number of merged patches), <|im_start|>assistant\n as the generation prompt.
CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for c in message['content'] %}{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% else %}{{ c['text'] }}{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def _corpus() -> list[str]:
    """Text the planner reads and writes: the prompt pieces, every task's instructions, contract outputs."""
    import numpy as np

    from robosteer.envs.registry import TASKS, get_task
    from robosteer.planners.contract import format_output
    from robosteer.planners.prompt import KEYFRAME_HEADER, SYSTEM, WINDOW_HEADER

    rng = np.random.default_rng(0)
    lines = [SYSTEM, KEYFRAME_HEADER, WINDOW_HEADER] + [f"Keyframe {k}: Frame {k}:" for k in range(1, 9)]
    for name in TASKS.names():
        for seed in range(3):
            lines.append(f"Task: {get_task(name).spec(seed).instruction}")
    for verb in ("pick", "place", "press", "move", "push"):
        for obj in ("container", "cube", "button", "peg", "stick"):
            for _ in range(6):
                x, y = rng.integers(0, 1001, size=2)
                pos = sorted(rng.choice(np.arange(1, 9), size=int(rng.integers(0, 3)), replace=False).tolist())
                lines.append(format_output(f"{verb} {obj} at <{x}, {y}>", pos))
    return lines * 4


def build_tokenizer(vocab_size: int = 600):
    """A byte-level BPE tokenizer (any text encodes) with Qwen's specials and chat template."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=SPECIALS, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(_corpus(), trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                                   additional_special_tokens=SPECIALS[1:])
    fast.chat_template = CHAT_TEMPLATE
    return fast


def tiny_config(arch: str, vocab: int, special_ids: dict[str, int], hidden: int = 64, layers: int = 2,
                init_range: float = 0.2):
    """A small Qwen2.5-VL or Qwen3-VL config (text width ``hidden``, ``layers`` decoder layers, a 2-layer
    vision tower of width 32). ``init_range``: the text weights' init std; the real models' 0.02 leaves a
    width-64 model's logits within about +-0.2 of uniform, out of LoRA's reach, so tests use a larger one."""
    ids = dict(image_token_id=special_ids["<|image_pad|>"], video_token_id=special_ids["<|video_pad|>"],
               vision_start_token_id=special_ids["<|vision_start|>"],
               vision_end_token_id=special_ids["<|vision_end|>"])
    heads, head_dim = 4, hidden // 4
    sec = [head_dim // 8, (head_dim // 2 - head_dim // 8) // 2]
    sec.append(head_dim // 2 - sum(sec))
    text = dict(vocab_size=vocab, hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=layers,
                num_attention_heads=heads, num_key_value_heads=2, max_position_embeddings=4096,
                tie_word_embeddings=False, initializer_range=init_range, bos_token_id=None, eos_token_id=special_ids["<|im_end|>"],
                pad_token_id=special_ids["<|endoftext|>"])
    if arch == "qwen2.5-vl":
        from transformers import Qwen2_5_VLConfig

        text["rope_parameters"] = {"rope_type": "default", "mrope_section": sec, "rope_theta": 1e6}
        vision = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=hidden,
                      patch_size=14, spatial_merge_size=2, temporal_patch_size=2, window_size=56,
                      fullatt_block_indexes=[1])
        return Qwen2_5_VLConfig(text_config=text, vision_config=vision, bos_token_id=None, **ids)
    if arch == "qwen3-vl":
        from transformers import Qwen3VLConfig

        text.update(head_dim=head_dim, rope_parameters={"rope_type": "default", "mrope_section": sec,
                                                        "mrope_interleaved": True, "rope_theta": 5e6})
        vision = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=hidden,
                      patch_size=16, spatial_merge_size=2, temporal_patch_size=2, deepstack_visual_indexes=[0],
                      num_position_embeddings=64)
        return Qwen3VLConfig(text_config=text, vision_config=vision, bos_token_id=None, **ids)
    from robosteer.errors import RobosteerError
    from robosteer.registry import did_you_mean

    raise RobosteerError(f"unknown architecture {arch!r}{did_you_mean(arch, list(ARCHS))}")


def preprocessor_config(arch: str) -> dict:
    """What the real checkpoints ship (Qwen2.5-VL: CLIP mean/std, 14 px patches; Qwen3-VL: 0.5/0.5, 16 px)."""
    if arch == "qwen3-vl":
        return {"image_processor_type": "Qwen2VLImageProcessorFast", "patch_size": 16, "merge_size": 2,
                "temporal_patch_size": 2, "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
                "size": {"shortest_edge": 65536, "longest_edge": 16777216}}
    return {"image_processor_type": "Qwen2VLImageProcessor", "patch_size": 14, "merge_size": 2,
            "temporal_patch_size": 2, "image_mean": [0.48145466, 0.4578275, 0.40821073],
            "image_std": [0.26862954, 0.26130258, 0.27577711], "min_pixels": 3136, "max_pixels": 12845056}


def build_tiny_model(out: str | Path, arch: str = "qwen2.5-vl", seed: int = 0, hidden: int = 64,
                     layers: int = 2) -> Path:
    """Write a random-weight ``arch`` checkpoint folder to ``out`` (returned); loads with ``from_pretrained``."""
    import torch
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    if arch not in ARCHS:
        tiny_config(arch, 0, {})  # raises the one-line error
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tok = build_tokenizer()
    special_ids = {s: tok.convert_tokens_to_ids(s) for s in SPECIALS}
    cfg = tiny_config(arch, len(tok), special_ids, hidden, layers)
    torch.manual_seed(seed)
    if arch == "qwen2.5-vl":
        from transformers import Qwen2_5_VLForConditionalGeneration as cls
    else:
        from transformers import Qwen3VLForConditionalGeneration as cls
    model = cls(cfg)
    model.save_pretrained(out)
    tok.save_pretrained(out)
    (out / "chat_template.jinja").write_text(CHAT_TEMPLATE)
    (out / "preprocessor_config.json").write_text(json.dumps(preprocessor_config(arch), indent=2) + "\n")
    return out


__all__ = ["ARCHS", "build_tiny_model", "build_tokenizer", "tiny_config", "preprocessor_config"]
