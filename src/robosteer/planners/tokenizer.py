"""A compact tokenizer for the embedded planner: output-skeleton pieces, task words, digits, and every
printable ASCII character as a fallback, so any string encodes and any token sequence decodes (a sampled
sequence can be malformed; the output parser counts it).

Numbers are spelled digit by digit, as Qwen's tokenizer does: coordinates are decoded coarse to fine.
"""

from __future__ import annotations

import re
import string

PAD, BOS, EOS, SEP = 0, 1, 2, 3
SPECIALS = ["<pad>", "<bos>", "<eos>", "<sep>"]
SKELETON = ['{"current_subtask": "', '", "keyframe_positions": [', "]}"]
PIECES = [" container", " button", " cube", " at", " <", ", ", ">", "pick", "place", "press"]
WORDS = (
    "task watch the video press button lift container that hides cube and put it back then "
    "red green blue yellow purple orange pick place move push insert peg hole into from bin mark stop "
    "times exactly once twice three four five route stick pattern lock order highlight same"
).split()
CHARS = [c for c in string.printable if c not in "\t\n\r\x0b\x0c"]


class Tokenizer:
    def __init__(self) -> None:
        words = [" " + w for w in WORDS] + WORDS
        vocab = SPECIALS + SKELETON + PIECES + [w for w in words if w not in PIECES] + CHARS
        seen: dict[str, int] = {}
        for tok in vocab:
            seen.setdefault(tok, len(seen))
        self.vocab = list(seen)
        self.ids = seen
        multi = sorted((t for t in self.vocab[len(SPECIALS):] if len(t) > 1), key=len, reverse=True)
        self._re = re.compile("|".join(re.escape(t) for t in multi) + r"|.", re.S)
        self.digit_ids = [self.ids[str(d)] for d in range(10)]

    def __len__(self) -> int:
        return len(self.vocab)

    def encode(self, text: str) -> list[int]:
        out = []
        for m in self._re.finditer(text):
            tok = m.group(0)
            out.append(self.ids.get(tok, self.ids["?"]))
        return out

    def decode(self, ids: list[int]) -> str:
        return "".join(self.vocab[i] for i in ids if i >= len(SPECIALS) and i < len(self.vocab))

    def encode_prompt(self, instruction: str) -> list[int]:
        """``<bos> Task: <instruction lower-cased> <sep>`` (kept per instruction: a rollout asks for the same few
        many times; a copy is returned)."""
        cache = self.__dict__.setdefault("_prompts", {})
        ids = cache.get(instruction)
        if ids is None:
            ids = cache[instruction] = [BOS] + self.encode("task: " + instruction.lower()) + [SEP]
            if len(cache) > 4096:
                cache.clear()
                cache[instruction] = ids
        return list(ids)
