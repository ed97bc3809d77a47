"""ManiSkill3 counting, referential and imitation tasks (the tabletop adapter): MemTable's specs in physics (the
sims extra; skipped without it)."""

import numpy as np
import pytest

pytest.importorskip("mani_skill")
pytestmark = pytest.mark.sim

from robosteer.coords import Subgoal  # noqa: E402
from robosteer.envs.maniskill.vec_env import AdapterVecEnv  # noqa: E402
from robosteer.envs.memtable.spec import BUTTON, CUBE  # noqa: E402
from robosteer.envs.registry import get_task  # noqa: E402
from robosteer.planners import make_planner  # noqa: E402
from robosteer.rollout import RolloutConfig, rollout  # noqa: E402

SEED = 20260601  # the first test seed


def _far(points, target):
    return max(points, key=lambda p: np.hypot(p[0] - target[0], p[1] - target[1]))


@pytest.mark.parametrize("task,suite", [("PickXtimes", "counting"), ("PickHighlight", "referential"),
                                        ("PatternLock", "imitation")])
def test_each_suite_has_a_physics_task_with_memtables_episode(task, suite):
    t = get_task(f"maniskill/{task}")
    assert t.simulator == "maniskill" and t.suite == suite
    assert t.spec(SEED).stages == get_task(task).spec(SEED).stages


def test_pattern_lock_plays_the_pattern_as_a_video_then_the_oracle_presses_it_in_order():
    env = AdapterVecEnv("maniskill/PatternLock")
    frames = env.reset([SEED])[0]
    spec = env.eps[0].spec
    pattern = [s.target for s in spec.stages]
    assert all(f.video for f in frames) and sum(f.key for f in frames) >= 3 * len(pattern)
    assert not frames[0].key and not frames[-1].key  # before the first glow, after the last
    # the glowing button is the yellow one: the first key frame's brightest button is the pattern's first
    glow = next(f for f in frames if f.key).image.astype(int)
    first = env.eps[0].state.slot_actor[pattern[0]]
    y, x = (int(round(v)) for v in env.centroid(0, first))
    assert glow[y, x, 1] > 180 and frames[-1].image[y, x, 1] < 100  # yellow, then red again
    for k in range(len(pattern)):
        looks = env.lookalikes(0)
        assert len(looks) == 9 - k  # every button not yet pressed looks alike
        assert len(env.world.alternatives(0)) == 8 - k
        env.step({0: env.oracle_subgoal(0)})
        assert env.info(0)["stage"] == k + 1, env.info(0)
    assert env.info(0)["success"]
    assert env.eps[0].state.pressed == set(pattern)


def test_pattern_lock_wrong_button_fails():
    env = AdapterVecEnv("maniskill/PatternLock")
    env.reset([SEED])
    target = env.oracle_subgoal(0).pixel_yx
    y, x = _far(env.lookalikes(0), target)
    env.step({0: Subgoal("press", "button", y, x, "pixel")})
    assert env.done(0) and env.info(0)["reason"] == "wrong button"


def test_pick_highlight_lit_cubes_are_key_frames_and_an_unlit_cube_fails():
    env = AdapterVecEnv("maniskill/PickHighlight")
    frames = env.reset([SEED])[0]
    spec = env.eps[0].spec
    lit = spec.stages[0].any_of
    assert sum(f.key for f in frames) >= 3 * len(lit) and not frames[-1].key
    cubes = [k for k, o in enumerate(spec.objects) if o.kind == CUBE]
    assert len(env.lookalikes(0)) == len(cubes)  # the cue is over: every cube looks alike
    unlit = next(k for k in cubes if k not in lit)
    y, x = env.centroid(0, env.eps[0].state.slot_actor[unlit])
    env.step({0: Subgoal("pick", "cube", y, x, "pixel")})
    assert env.done(0) and env.info(0)["reason"] == "wrong cube"


def test_pick_xtimes_counts_repetitions_and_an_early_press_fails():
    env = AdapterVecEnv("maniskill/PickXtimes")
    env.reset([SEED])
    spec = env.eps[0].spec
    button = next(k for k, o in enumerate(spec.objects) if o.kind == BUTTON)
    assert env.world.alternatives(0) == []  # the first pick: nothing to count yet
    env.step({0: env.oracle_subgoal(0)})  # pick
    assert env.info(0)["stage"] == 1 and env.eps[0].state.held == 1
    new = env.step({0: env.oracle_subgoal(0)})[0]  # and back on its pad: a repetition done, a key frame
    assert env.info(0)["stage"] == 2 and env.eps[0].state.held == -1 and any(f.key for f in new)
    alts = env.world.alternatives(0)
    assert [a[0] for a in alts] == ["press"]  # "press the button now" looks as right as "once more"
    by, bx = env.centroid(0, env.eps[0].state.slot_actor[button])
    assert np.hypot(alts[0][2] - by, alts[0][3] - bx) < 1.0
    env.step({0: Subgoal("press", "button", by, bx, "pixel")})
    assert env.done(0) and env.info(0)["reason"] == "pressed too early"


def test_memoryless_guesses_among_the_alternatives_on_physics():
    cfg = RolloutConfig(oracle_stages=frozenset())
    res = rollout("maniskill/PatternLock", [SEED, SEED + 1], make_planner("memoryless"), cfg)
    assert all(r.valid for r in res)
    assert {r.reason for r in res if not r.success} <= {"wrong button"}
    assert [c.subgoal.split()[0] for c in res[0].calls][:1] == ["press"]
