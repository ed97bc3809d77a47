import copy

import gymnasium as gym
import numpy as np
import pytest

import robosteer  # noqa: F401  (registers the gym ids)
from robosteer.envs.memtable import MemTableVecEnv
from robosteer.envs.memtable.render import render
from robosteer.envs.memtable.spec import CONTAINER
from robosteer.envs.registry import SPLITS, TASKS, get_task, parse_seed_range, resolve_tasks, split_seeds
from robosteer.errors import RobosteerError
from robosteer.planners import make_planner
from robosteer.rollout import rollout

PERMANENCE = ["ButtonUnmask", "VideoUnmask", "ButtonUnmaskSwap", "VideoUnmaskSwap"]


def test_registry_has_the_four_permanence_tasks():
    assert [t for t in TASKS if get_task(t).suite == "permanence" and get_task(t).simulator == "memtable"] == PERMANENCE
    assert resolve_tasks("suite:permanence") == list(PERMANENCE)
    with pytest.raises(RobosteerError, match="did you mean 'ButtonUnmaskSwap'"):
        get_task("ButtonUnmaskSwp")


def test_lockstep_batches_are_capped_per_process_only_for_tasks_that_hold_a_scene_per_episode():
    from robosteer.envs.task import lockstep_batch

    memtable, physics = get_task("ButtonUnmaskSwap"), get_task("maniskill/ButtonUnmaskSwap")
    assert memtable.max_lockstep == 0 and physics.max_lockstep == 8
    assert lockstep_batch(memtable, 128, 2) == 128
    assert lockstep_batch(physics, 128, 2) == 16 and lockstep_batch(physics, 128, 0) == 8
    assert lockstep_batch(physics, 5, 2) == 5


def test_seed_splits_are_disjoint_and_parsed():
    ranges = sorted(SPLITS.values())
    assert all(a[1] <= b[0] for a, b in zip(ranges, ranges[1:]))
    assert split_seeds("test", 3) == [20260601, 20260602, 20260603]
    assert parse_seed_range("5-7") == [5, 6, 7] and parse_seed_range("9") == [9]
    for bad in ("7-5", "a-b", "-3", "1-2-3"):
        with pytest.raises(RobosteerError):
            parse_seed_range(bad)


def test_same_seed_same_spec():
    t = get_task("ButtonUnmaskSwap")
    assert t.spec(123) == t.spec(123)
    assert t.spec(123) != t.spec(124)


@pytest.mark.parametrize("task", ["ButtonUnmaskSwap", "VideoUnmaskSwap", "BinFill", "StopCube", "MoveCube",
                                  "RouteStick", "InsertPeg", "PatternLock"])
def test_alone_equals_inside_a_batch_of_64(task):
    seed = 20260650
    alone = rollout(task, [seed], make_planner("oracle"), keep_frames=True)[0]
    seeds = list(range(20260601, 20260601 + 64))
    batch = rollout(task, seeds, make_planner("oracle"), keep_frames=True)
    inside = batch[seeds.index(seed)]
    assert (alone.success, alone.status, alone.steps, alone.progress) == (
        inside.success, inside.status, inside.steps, inside.progress)
    assert sorted(alone.frames) == sorted(inside.frames)
    for k in alone.frames:
        assert alone.frames[k].image.tobytes() == inside.frames[k].image.tobytes()
    assert [c.subgoal for c in alone.calls] == [c.subgoal for c in inside.calls]


def _permute_hidden(world, i):
    """Rotate which closed container hides which cube. Returns the permuted world."""
    w = copy.deepcopy(world)
    conts = [j for j in range(w.m) if w.kind[i, j] == CONTAINER and w.raise_[i, j] == 0 and w.held[i] != j]
    covers = [int(w.covers[i, j]) for j in conts]
    rot = covers[1:] + covers[:1]
    for j, c in zip(conts, rot):
        w.covers[i, j] = c
        if c >= 0:
            w.pos[i, c] = w.pos[i, j]
    return w, dict(zip(conts, covers)), dict(zip(conts, rot))


@pytest.mark.parametrize("task", PERMANENCE)
def test_current_frame_does_not_reveal_the_answer_at_a_pick(task):
    """At every pick decision, moving the hidden cubes to other containers changes the correct answer but not
    one pixel of the current frame: only memory can tell the cases apart."""
    env = MemTableVecEnv(task)
    checked = 0
    for seed in split_seeds("val", 5):
        env.reset([seed])
        while not env.done(0):
            if env.info(0)["stage_verb"] == "pick":
                w2, before, after = _permute_hidden(env.world, 0)
                assert before != after  # the hiding container of some cube changed
                assert render(env.world, [0]).tobytes() == render(w2, [0]).tobytes()
                assert len(env.lookalikes(0)) >= 2  # the target looks like other containers
                checked += 1
            env.step({0: env.oracle_subgoal(0)})
    assert checked >= 5


def test_reveal_frames_show_the_cubes():
    env = MemTableVecEnv("ButtonUnmaskSwap")
    frames = env.reset([20260601])[0]
    assert frames[0].key  # containers start open: the cubes are visible
    w2, _, _ = _permute_hidden(env.world, 0)  # nothing is closed yet: no change possible
    assert render(env.world, [0]).tobytes() == render(w2, [0]).tobytes()


def test_gymnasium_env_passes_the_checker():
    import warnings

    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no checker warnings either
        check_env(gym.make("robosteer/VideoUnmaskSwap-v0").unwrapped)


def test_gymnasium_make_and_control_level_stepping():
    env = gym.make("robosteer/ButtonUnmaskSwap-v0")
    obs, info = env.reset(seed=20260601)
    assert obs["image"].shape == (256, 256, 3) and obs["image"].dtype == np.uint8
    assert "Press the button" in obs["instruction"]
    assert info["status"] == "ongoing" and info["grounded_subgoal"].startswith("press button at <")
    y, x = (int(v) for v in info["grounded_subgoal"].split("<")[1].rstrip(">").split(","))
    total = 0.0
    for _ in range(80):  # steer straight to the button, then close the gripper
        gy, gx = obs["state"][:2]
        d = np.clip([(y - gy) / 6.0, (x - gx) / 6.0], -1, 1)
        close = 1.0 if abs(y - gy) < 1 and abs(x - gx) < 1 else -1.0
        obs, r, term, trunc, info = env.step(np.array([d[0], d[1], close], np.float32))
        total += r
        if info["progress"] > 0:
            break
    assert info["progress"] == pytest.approx(0.25) and total == pytest.approx(0.25)
    assert info["subgoal"].startswith("lift the container hiding")
    env.close()


def test_unknown_verb_executes_nothing():
    from robosteer.coords import Subgoal

    env = MemTableVecEnv("ButtonUnmask")
    env.reset([1])
    t0 = env.info(0)["steps"]
    out = env.step({0: Subgoal("dance", "button", 100, 100)})
    assert out[0] == [] and env.info(0)["steps"] == t0


def test_subgoal_level_step_takes_actor_text():
    env = MemTableVecEnv("ButtonUnmask")
    env.reset([20260601])
    text = env.info(0)["grounded_subgoal"]
    frames = env.step({0: text})[0]
    assert frames and env.info(0)["stage"] == 1  # the press happened
    t = env.info(0)["steps"]
    assert env.step({0: "pick container at <300, 20>"})[0] == [] and env.info(0)["steps"] == t
    assert env.step({0: "lift it"})[0] == []
