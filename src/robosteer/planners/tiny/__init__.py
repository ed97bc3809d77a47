"""The embedded vision-language planner: plain PyTorch, learns MemTable from scratch on a CPU.

Architecture (``TinyConfig``):

* a shared convolutional frame encoder: 64x64 RGB -> an 8x8 grid of ``d_model`` patch tokens, plus a learned
  2-D position embedding (so coordinates can be read off the grid);
* frame embeddings for role (keyframe buffer vs recent window), 1-indexed position in its list (what
  ``keyframe_positions`` refers to), and recency (0 = the current frame);
* a pre-LN autoregressive text decoder (causal self-attention, cross-attention to every patch token of every
  frame shown, MLP) over the compact :class:`~robosteer.planners.tokenizer.Tokenizer`.

It implements the whole planner interface: batched ``generate`` (greedy or sampled with temperature; per-token
log-probabilities), ``logprobs`` with gradient for the RL losses, ``save``/``load`` (safetensors + JSON) and a
frozen ``reference`` copy.

Modules: ``model`` (the network), ``decode`` (the token loops), ``planner`` (layout, caches, generation, the
teacher-forced pass, save and load), the shape of :mod:`robosteer.planners.hf`.
"""

from robosteer.planners.tiny.model import MAX_KEYFRAMES, MAX_WINDOW, TinyVLM
from robosteer.planners.tiny.planner import TinyPlanner
from robosteer.planners.tiny_config import TinyConfig

__all__ = ["MAX_KEYFRAMES", "MAX_WINDOW", "TinyConfig", "TinyPlanner", "TinyVLM"]
