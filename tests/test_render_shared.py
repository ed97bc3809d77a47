"""Frames drawn once per distinct state: episodes whose drawn state is equal share one image, and a change to
anything the renderer draws gives the episode its own, correct frame."""

from __future__ import annotations

import copy

import numpy as np

from robosteer.envs.memtable import MemTableVecEnv
from robosteer.envs.memtable.render import render, render_distinct
from robosteer.envs.memtable.spec import BUTTON, CONTAINER, CUBE


def _alone(world, i):
    return render(world, [i])[0]


def test_equal_states_share_a_frame_and_every_drawn_difference_splits_them():
    env = MemTableVecEnv("ButtonUnmaskSwap")
    env.reset([11, 11, 12])
    w = env.world
    frames, which = render_distinct(w, [0, 1, 2])
    assert len(frames) == 2 and which[0] == which[1] != which[2]
    for o in range(3):
        assert np.array_equal(frames[which[o]], _alone(w, o))
    kind = w.kind[1].tolist()
    button, cont, cube = kind.index(BUTTON), kind.index(CONTAINER), kind.index(CUBE)

    def moved(x, j, d):
        x[1, j] = x[1, j] + d

    changes = {
        "pos": lambda v: moved(v.pos, cube, (0, 30)), "gpos": lambda v: v.gpos.__setitem__(1, v.gpos[1] + 15),
        "gclosed": lambda v: v.gclosed.__setitem__(1, not v.gclosed[1]),
        "lit": lambda v: v.lit.__setitem__((1, button), True),
        "pressed": lambda v: v.pressed.__setitem__((1, button), 5),
        "raise_": lambda v: v.raise_.__setitem__((1, cont), 12.0),
        "half": lambda v: v.half.__setitem__((1, button), v.half[1, button] + 4),
        "held": lambda v: v.held.__setitem__(1, cont),
        "color": lambda v: v.color[1].__setitem__(cube, "purple" if v.color[1][cube] != "purple" else "orange"),
    }
    drawn = 0
    for name, change in changes.items():
        v = copy.deepcopy(w)
        change(v)
        a, b = _alone(v, 0), _alone(v, 1)
        frames, which = render_distinct(v, [0, 1])
        assert np.array_equal(frames[which[0]], a) and np.array_equal(frames[which[1]], b), name
        if not np.array_equal(a, b):
            drawn += 1
            assert which[0] != which[1], f"{name}: a drawn difference shared one frame"
    assert drawn >= 8  # the changes above are visible: each one exercised the comparison


def test_the_vec_env_gives_equal_states_one_image_object():
    env = MemTableVecEnv("ButtonUnmaskSwap")
    first = env.reset([5, 5, 6])
    assert first[0][-1].image is first[1][-1].image
    assert first[2][-1].image is not first[0][-1].image
    assert np.array_equal(first[0][-1].image, render(env.world, [0])[0])
