"""The ``hf`` planner backend (Qwen2.5-VL / Qwen3-VL + LoRA), one package:

=============  ================================================================================
``config``     :class:`HFConfig`, the ``--hf KEY=VALUE`` settings
``vision``     the Qwen-VL patchifier in NumPy, the visual-embedding cache, batched vision attention
``sampling``   token choice (greedy / seeded sampling) with log-probabilities, banned placeholders
``prefill``    M-RoPE positions, the prefill in either padding layout, kept prompt prefixes
``decode``     robosteer's decode loop over static KV buffers (one CUDA graph per shape)
``compile``    ``torch.compile`` of repeated blocks, swapped in while a prefill or a capture runs
``adapters``   LoRA targets, the adapter views used for sampling, freezing, the KL reference
``planner``    :class:`HFPlanner`, which composes the above
``tiny``       random-weight Qwen-VL folders with a locally trained tokenizer (tests, first contact)
=============  ================================================================================

Importing the package loads only the config; the planner and the patchifier (torch, transformers) load when
first asked for.
"""

from robosteer.planners.hf.config import HFConfig

__all__ = ["FrameProcessor", "HFConfig", "HFPlanner", "smart_resize"]


def __getattr__(name: str):
    if name == "HFPlanner":
        from robosteer.planners.hf.planner import HFPlanner

        return HFPlanner
    if name in ("FrameProcessor", "smart_resize"):
        from robosteer.planners.hf import vision

        return getattr(vision, name)
    raise AttributeError(name)
