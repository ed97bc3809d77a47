"""Optional grammar-constrained decoding for the output contract (off by default).

A small automaton over the compact tokenizer's pieces allows only sequences of the form
``{"current_subtask": "<verb><object> at <d+, d+>", "keyframe_positions": [d+, ...]}`` followed by EOS.
Coordinates get at most three digits (0..999, inside Qwen's 0..1000 range) and keyframe positions are one
digit 1..8 (the window's maximum length); a position past a shorter window is still the parser's to catch.
"""

from __future__ import annotations

import torch

from robosteer.planners.tokenizer import EOS, SKELETON, Tokenizer

VERBS = ("pick", "place", "press", "move", "push")
OBJECTS = (" container", " button", " cube")
MAX_DIGITS = 3  # coordinate digits
POSITION_DIGITS = "12345678"


class OutputGrammar:
    def __init__(self, tok: Tokenizer):
        self.vocab = len(tok)
        ids = tok.ids
        digits = set(tok.digit_ids)
        self.digits = digits
        self.digits_zero = tok.digit_ids[0]
        self.positions = {tok.ids[d] for d in POSITION_DIGITS}
        t0, t1, t2 = (ids[s] for s in SKELETON)
        self.comma, self.lt, self.gt, self.at = ids[", "], ids[" <"], ids[">"], ids[" at"]
        self.t1, self.t2 = t1, t2
        # state -> allowed token ids (digit-count dependent states handled in allowed())
        self.fixed = {
            0: {t0},
            1: {ids[v] for v in VERBS},
            2: {ids[o] for o in OBJECTS},
            3: {self.at},
            4: {self.lt},
            9: {t1},
            13: {EOS},
        }
        self._cache: dict[tuple[int, int], torch.Tensor] = {}
        self._forced: dict[tuple, list[int]] = {}

    def start(self) -> tuple[int, int]:
        return (0, 0)

    def allowed(self, state: tuple[int, int]) -> set[int]:
        s, n = state
        if s in self.fixed:
            return self.fixed[s]
        more = self.digits if n < MAX_DIGITS else set()
        if s in (5, 7):  # a coordinate's first digit
            return self.digits
        if s == 6:
            return more | {self.comma}
        if s == 8:
            return more | {self.gt}
        if s == 10:  # empty list or first position
            return self.positions | {self.t2}
        if s == 12:
            return self.positions
        if s == 11:
            return {self.comma, self.t2}
        return {EOS}

    def advance(self, state: tuple[int, int], token: int) -> tuple[int, int]:
        s, n = state
        if token not in self.allowed(state):
            return (13, 0)  # off-grammar (cannot happen under the mask); finish
        if s in (0, 1, 2, 3):
            return (s + 1, 0)
        if s == 4:
            return (5, 0)
        zero = token == self.digits_zero
        if s == 5:
            return (6, MAX_DIGITS if zero else 1)  # no leading zeros: JSON would reject them
        if s == 6:
            return (6, n + 1) if token in self.digits else (7, 0)
        if s == 7:
            return (8, MAX_DIGITS if zero else 1)
        if s == 8:
            return (8, n + 1) if token in self.digits else (9, 0)
        if s == 9:
            return (10, 0)
        if s in (10, 12):
            return (11, 0) if token in self.positions else (13, 0)
        if s == 11:
            return (12, 0) if token == self.comma else (13, 0)
        return (13, 0)

    def forced(self, state: tuple[int, int], most: int = 2) -> list[int]:
        """The tokens the grammar leaves no choice about from ``state`` on (at most ``most``; through EOS at
        the latest): a draft for the decode loop to check against the model's own samples."""
        key = (state, most)
        got = self._forced.get(key)
        if got is None:
            got = []
            while len(got) < most:
                allowed = self.allowed(state)
                if len(allowed) != 1:
                    break
                (tok,) = allowed
                got.append(tok)
                if tok == EOS:
                    break
                state = self.advance(state, tok)
            self._forced[key] = got
        return got

    def tables(self) -> tuple[dict[tuple[int, int], int], torch.Tensor, torch.Tensor]:
        """The automaton as tables for a decode loop that stays on the device: every state's index, the
        additive masks ``[S, V]`` (as :meth:`mask`) and the transitions ``[S, V]`` (as :meth:`advance`)."""
        states = [(s, n) for s in range(14) for n in range(MAX_DIGITS + 1)]
        index = {st: i for i, st in enumerate(states)}
        masks = self.mask(states)
        trans = torch.tensor([[index[self.advance(st, t)] for t in range(self.vocab)] for st in states])
        return index, masks, trans

    def mask(self, states: list[tuple[int, int]]) -> torch.Tensor:
        """[B, V] additive mask: 0 where allowed, -inf elsewhere."""
        rows = []
        for st in states:
            m = self._cache.get(st)
            if m is None:
                m = torch.full((self.vocab,), float("-inf"))
                m[list(self.allowed(st))] = 0.0
                self._cache[st] = m
            rows.append(m)
        return torch.stack(rows)
