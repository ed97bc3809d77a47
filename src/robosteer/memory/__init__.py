from robosteer.memory.keyframes import KeyframeBuffer
from robosteer.memory.window import MemoryMode, MemoryState

__all__ = ["KeyframeBuffer", "MemoryMode", "MemoryState"]
