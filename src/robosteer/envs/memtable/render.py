"""Lazy 256x256 rendering of MemTable episodes (numpy slicing only; called where a frame is consumed)."""

from __future__ import annotations

import numpy as np

from robosteer.envs.memtable.spec import BIN, BUTTON, COLORS, CONTAINER, CUBE, PAD, WALL
from robosteer.envs.memtable.world import World

SIZE = 256
LIFT_PX = 22  # a lifted container is drawn this far above its slot (its cube shows below)

_TABLE = (205, 185, 150)
_CONTAINER = np.array((139, 112, 84), np.uint8)
_CONTAINER_EDGE = np.array((88, 66, 46), np.uint8)
_SHADOW = np.array((170, 150, 118), np.uint8)
_BUTTON = np.array((200, 40, 40), np.uint8)
_BUTTON_DONE = np.array((120, 70, 70), np.uint8)
_GRIPPER = np.array((45, 45, 55), np.uint8)
_PAD = np.array((235, 228, 210), np.uint8)
_PAD_EDGE = np.array((150, 140, 120), np.uint8)
_BIN = np.array((70, 90, 110), np.uint8)
_BIN_EDGE = np.array((40, 55, 70), np.uint8)
_GLOW = np.array((255, 245, 120), np.uint8)
_WALL = np.array((95, 95, 100), np.uint8)
_WALL_EDGE = np.array((60, 60, 66), np.uint8)
CUBE_LIFT_PX = 8  # a lifted cube is drawn this far up, its shadow on the table
_RGB = {name: np.array(c, np.uint8) for name, c in COLORS.items()}


def _base() -> np.ndarray:
    rng = np.random.default_rng(0)  # fixed texture: identical for every episode
    img = np.empty((SIZE, SIZE, 3), np.int16)
    img[:] = _TABLE
    img += rng.integers(-6, 7, size=(SIZE, SIZE, 1), dtype=np.int16)
    img[:, ::32] -= 10  # plank seams
    return np.clip(img, 0, 255).astype(np.uint8)


BASE = _base()
_R = 10
_yy, _xx = np.mgrid[-_R : _R + 1, -_R : _R + 1]
_DISC = (_yy**2 + _xx**2) <= _R**2


def _paste(img: np.ndarray, y0: int, x0: int, patch: np.ndarray) -> None:
    """Copy ``patch`` with its top-left corner at (y0, x0), clipped to the image."""
    h, w = patch.shape[:2]
    sy, sx = max(0, -y0), max(0, -x0)
    ey, ex = min(h, SIZE - y0), min(w, SIZE - x0)
    if ey > sy and ex > sx:
        img[y0 + sy : y0 + ey, x0 + sx : x0 + ex] = patch[sy:ey, sx:ex]


def _fill(img: np.ndarray, y0: int, x0: int, y1: int, x1: int, color) -> None:
    img[max(y0, 0) : max(min(y1, SIZE), 0), max(x0, 0) : max(min(x1, SIZE), 0)] = color


def _square(half: int, edge: np.ndarray, body: np.ndarray, edge_w: int, dot: int = 0) -> np.ndarray:
    n = 2 * half + 1
    p = np.empty((n, n, 3), np.uint8)
    p[:] = edge
    p[edge_w : n - edge_w, edge_w : n - edge_w] = body
    if dot:
        c = half
        p[c - dot : c + dot + 1, c - dot : c + dot + 1] = edge
    return p


_sprites: dict[tuple, np.ndarray] = {}


def _sprite(key: tuple) -> np.ndarray:
    """Prebuilt patches: ('container', half), ('cube', half, color)."""
    sp = _sprites.get(key)
    if sp is None:
        if key[0] == "container":
            sp = _square(key[1], _CONTAINER_EDGE, _CONTAINER, 2, dot=3)
        elif key[0] == "lifted":
            sp = _square(key[1], _CONTAINER_EDGE, _CONTAINER, 2)
        elif key[0] == "shadow":
            sp = _square(key[1], _SHADOW, _SHADOW, 0)
        elif key[0] == "pad":
            sp = _square(key[1], _PAD_EDGE, _PAD, 2)
        elif key[0] == "bin":
            sp = _square(key[1], _BIN_EDGE, _BIN, 3, dot=4)
        elif key[0] == "glow":
            sp = _square(key[1], _GLOW, _GLOW, 0)
        elif key[0] == "wall":
            sp = _square(key[1], _WALL_EDGE, _WALL, 2)
        else:
            rgb = _RGB[key[2]]
            sp = _square(key[1], rgb // 2 + 40, rgb, 1)
        _sprites[key] = sp
    return sp


_discs: dict[int, np.ndarray] = {_R: _DISC}


def _disc(img: np.ndarray, cy: int, cx: int, color: np.ndarray, r: int = _R) -> None:
    mask = _discs.get(r)
    if mask is None:
        yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
        mask = _discs[r] = (yy**2 + xx**2) <= r**2
    y0, x0 = cy - r, cx - r
    sy0, sx0 = max(0, -y0), max(0, -x0)
    sy1, sx1 = min(2 * r + 1, SIZE - y0), min(2 * r + 1, SIZE - x0)
    if sy1 <= sy0 or sx1 <= sx0:
        return
    view = img[y0 + sy0 : y0 + sy1, x0 + sx0 : x0 + sx1]
    view[mask[sy0:sy1, sx0:sx1]] = color


def render(world: World, idx: "list[int] | np.ndarray | None" = None) -> np.ndarray:
    """Frames of episodes ``idx`` (default all): uint8 [len(idx), 256, 256, 3]."""
    frames, which = render_distinct(world, idx)
    return frames if len(frames) == len(which) else frames[which]


def render_distinct(world: World, idx: "list[int] | np.ndarray | None" = None,
                    share: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The distinct frames of episodes ``idx`` (default all), uint8 [K, 256, 256, 3], and which of them each
    episode shows, int64 [len(idx)]. Episodes whose drawn state is equal (everything below reads, compared
    exactly) are drawn once: the K episodes of an RL group share a seed, and until their choices differ they
    share most frames (``benchmarks/bench_rl.py --sections frames``). ``share=False``: every episode drawn
    (benchmarks)."""
    idx = np.arange(world.n) if idx is None else np.asarray(idx, np.int64)
    if len(idx) == 0:
        return np.empty((0, SIZE, SIZE, 3), np.uint8), np.zeros(0, np.int64)
    state = [world.covered()[idx], world.kind[idx], np.rint(world.pos[idx]).astype(np.int64),
             np.rint(world.home[idx]).astype(np.int64), np.rint(world.half[idx]).astype(np.int64),
             np.rint(world.raise_[idx]).astype(np.int64), world.pressed[idx] > 0, world.held[idx],
             np.rint(world.gpos[idx]).astype(np.int64), world.gclosed[idx], world.lit[idx], world.lifted[idx]]
    rows = np.concatenate([np.ascontiguousarray(a).reshape(len(idx), -1).view(np.uint8) for a in state], 1)
    first: dict[bytes, int] = {}
    which = np.empty(len(idx), np.int64)
    for o, i in enumerate(idx.tolist()):
        key = rows[o].tobytes() + "\0".join(world.color[i]).encode() if share else o
        which[o] = first.setdefault(key, len(first))
    keep = np.unique(which, return_index=True)[1]  # the first episode showing each distinct frame
    sel = idx[keep]
    out = np.empty((len(sel), SIZE, SIZE, 3), np.uint8)
    out[:] = BASE
    covered, kinds, pos, home, halves, raised, pressed, held_all, gpos, gclosed, lit, lifted = (
        a[keep].tolist() for a in state)
    for o, i in enumerate(sel.tolist()):
        img = out[o]
        kind, p, half, held, cov = kinds[o], pos[o], halves[o], held_all[o], covered[o]
        colors = world.color[i]
        conts = [j for j, k in enumerate(kind) if k == CONTAINER]
        for j, k in enumerate(kind):
            if k == WALL:
                _paste(img, p[j][0] - half[j], p[j][1] - half[j], _sprite(("wall", half[j])))
            if k in (PAD, BIN):
                if lit[o][j]:
                    _paste(img, p[j][0] - half[j] - 3, p[j][1] - half[j] - 3, _sprite(("glow", half[j] + 3)))
                _paste(img, p[j][0] - half[j], p[j][1] - half[j], _sprite(("pad" if k == PAD else "bin", half[j])))
        for j, k in enumerate(kind):
            if k == BUTTON:
                r = max(_R, half[j])
                if lit[o][j]:
                    _paste(img, p[j][0] - r - 3, p[j][1] - r - 3, _sprite(("glow", r + 3)))
                _disc(img, p[j][0], p[j][1], _BUTTON_DONE if pressed[o][j] else _BUTTON, r)
        if held >= 0 and kind[held] == CONTAINER:  # shadow of a lifted container on its slot
            h = half[held]
            _paste(img, home[o][held][0] - h, home[o][held][1] - h, _sprite(("shadow", h)))
        for j, k in enumerate(kind):
            if k == CUBE and not cov[j]:
                h = half[j]
                up = CUBE_LIFT_PX if (lifted[o][j] or held == j) else 0
                if up:
                    _paste(img, p[j][0] - h, p[j][1] - h, _sprite(("shadow", h)))
                if lit[o][j]:
                    _paste(img, p[j][0] - up - h - 3, p[j][1] - h - 3, _sprite(("glow", h + 3)))
                _paste(img, p[j][0] - up - h, p[j][1] - h, _sprite(("cube", h, colors[j])))
        for j in conts:
            h, r, (y, x) = half[j], raised[o][j], p[j]
            if j == held:
                _paste(img, y - LIFT_PX - h, x - h, _sprite(("lifted", h)))
            elif r > 0:  # open: a hovering outline, contents visible
                y -= r
                _fill(img, y - h, x - h, y - h + 3, x + h + 1, _CONTAINER_EDGE)
                _fill(img, y + h - 2, x - h, y + h + 1, x + h + 1, _CONTAINER_EDGE)
                _fill(img, y - h, x - h, y + h + 1, x - h + 3, _CONTAINER_EDGE)
                _fill(img, y - h, x + h - 2, y + h + 1, x + h + 1, _CONTAINER_EDGE)
            else:
                _paste(img, y - h, x - h, _sprite(("container", h)))
        gy, gx = gpos[o]
        if held >= 0 and kind[held] == CONTAINER:
            gy -= LIFT_PX
        w = 5 if gclosed[o] else 9
        _fill(img, gy - 5, gx - w - 1, gy + 6, gx - w + 2, _GRIPPER)
        _fill(img, gy - 5, gx + w - 1, gy + 6, gx + w + 2, _GRIPPER)
        _fill(img, gy - 7, gx - w - 1, gy - 4, gx + w + 2, _GRIPPER)
    return out, which
