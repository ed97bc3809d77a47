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
``workload``   MemER-sized requests and timing helpers shared by the benchmarks and their tests
=============  ================================================================================
"""

from robosteer.planners.hf.config import HFConfig
from robosteer.planners.hf.planner import HFPlanner
from robosteer.planners.hf.vision import FrameProcessor, smart_resize

__all__ = ["FrameProcessor", "HFConfig", "HFPlanner", "smart_resize"]
