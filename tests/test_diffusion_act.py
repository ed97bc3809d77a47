"""From videos to actions on MemTable-Goal: the expert's own videos must become plans that succeed about as
often as the expert does (on evaluation states), a video in which nothing happens must give no plan (counted
invalid), and noise must never crash an episode."""

import numpy as np
import pytest

from robosteer.diffusion.act import memtable_plan
from robosteer.diffusion.data import record_episodes
from robosteer.diffusion.evaluate import run_memtable, summarise
from robosteer.envs.memtable.goal import GoalEnv
from robosteer.envs.suites import get_suite

SIZE = 32


def expert_videos(tasks, states):
    suite = get_suite("memtable")
    env = suite.make_env(tasks, states, frame_size=SIZE)
    eps = record_episodes(env, suite.expert(env))

    def videos(frames, instr, goals, seeds, idx):
        out = []
        for i in idx:
            fr = eps[i][1]
            out.append(fr[np.linspace(0, len(fr) - 1, 8).round().astype(int)[1:]])
        return np.stack(out)

    return videos, float(np.mean([ok for ok, _ in eps]))


def test_expert_videos_become_plans_that_succeed_as_often_as_the_expert():
    tasks = [t for t in range(10) for _ in range(10)]
    states = [s for _ in range(10) for s in range(10)]
    videos, expert = expert_videos(tasks, states)
    res = summarise(run_memtable(videos, tasks, states, SIZE, None, "none"), {})
    assert res["valid_episodes"] == 100
    assert res["success"] >= expert - 0.12, (res["success"], expert)
    assert res["success"] >= 0.8


def test_a_still_video_gives_no_plan_and_noise_never_crashes():
    env = GoalEnv([1, 3], [0, 1], size=SIZE, resample="area")
    frames = env.observe([0, 1])
    still = np.repeat(frames[:, None], 7, axis=1)
    for i in range(2):
        plan = memtable_plan(env.world, i, still[i])
        assert not plan.valid and "nothing changes" in plan.reason
    rng = np.random.default_rng(0)

    def noise(frames, instr, goals, seeds, idx):
        return rng.integers(0, 256, size=(len(idx), 7, SIZE, SIZE, 3), dtype=np.uint8)

    for replan in ("none", "full"):
        recs = run_memtable(noise, [0, 1, 6], [0, 1, 2], SIZE, None, replan)
        assert len(recs) == 3 and all(r["videos"] >= 1 for r in recs)
        if replan == "none":
            assert all(r["videos"] == 1 for r in recs)
        else:
            assert all(r["videos"] <= 6 for r in recs)


def test_full_replanning_recovers_from_a_still_first_video():
    tasks, states = [6, 2], [3, 4]
    good, _ = expert_videos(tasks, states)
    calls = {"n": 0}

    def first_still(frames, instr, goals, seeds, idx):
        calls["n"] += 1
        if calls["n"] == 1:
            return np.repeat(frames[:, None], 7, axis=1)
        return good(frames, instr, goals, seeds, idx)

    nr = run_memtable(first_still, tasks, states, SIZE, None, "none")
    assert not any(r["success"] for r in nr) and all(not r["first_plan_valid"] for r in nr)
    calls["n"] = 0
    full = run_memtable(first_still, tasks, states, SIZE, None, "full")
    assert all(r["videos"] >= 2 for r in full)
    assert sum(r["success"] for r in full) >= 1


@pytest.mark.parametrize("bad,fix", [("nope", "sim, none, generator:MODULE:FUNCTION or command:CMD"),
                                     ("generator:only", "write generator:MODULE:FUNCTION")])
def test_unknown_goal_source_is_one_line(bad, fix):
    from robosteer.diffusion.goals import check_source
    from robosteer.errors import RobosteerError

    with pytest.raises(RobosteerError) as e:
        check_source(bad)
    msg = str(e.value)
    assert repr(bad) in msg and msg.endswith(fix) and "\n" not in msg
    assert [check_source(ok) for ok in ("sim", "none", "generator:m:f")] == ["sim", "none", "generator:m:f"]


def test_chains_are_feasible_and_goal_frames_carry_them():
    from robosteer.diffusion.evaluate import summarise_chains
    from robosteer.diffusion.goals import sim_chain_goals
    from robosteer.envs.memtable.goal import CHAIN_LEN, GOAL_TASKS, GoalExpert, chain

    chains = [chain(i) for i in range(30)]
    assert chain(7) == chains[7]  # fixed per index
    for c in chains:
        names = [GOAL_TASKS[t].name for t in c.tasks]
        assert 1 <= len(names) <= CHAIN_LEN and sum("press" in n for n in names) <= 1
        assert c.stage_end[-1] == len(c.spec.stages)
    env = GoalEnv([], [], size=SIZE, resample="area", chains=chains)
    ex = GoalExpert(env)
    while not env.world.done.all():
        env.step(ex.act())
    done = [int(np.searchsorted(c.stage_end, env.world.stage[i], side="right")) for i, c in enumerate(chains)]
    assert np.mean(done) >= 3.0  # the expert gets most chains most of the way
    goals = sim_chain_goals(chains, SIZE)

    def goal_videos(frames, instr, g, seeds, idx):  # a video that ends on the task's goal frame
        return np.repeat(g[:, None], 7, axis=1)

    res = summarise_chains(run_memtable(goal_videos, [], [], SIZE, goals, "none", chains=chains), {})
    assert res["avg_seq_len"] >= 2.5 and res["chains"] == 30
    shares = [a["share"] for a in res["at_least"]]
    assert shares == sorted(shares, reverse=True)
    still = summarise_chains(run_memtable(lambda f, i, g, s, idx: np.repeat(f[:, None], 7, axis=1), [], [], SIZE,
                                          None, "none", chains=chains), {})
    assert still["avg_seq_len"] == 0.0  # no plan from a still video: no task done


def _wrong_shape(frames, instructions):
    return frames[:, :8]


def _same(frames, instructions):
    return frames.copy()


def _raises(frames, instructions):
    raise ValueError("model not loaded")


def test_goal_generators_are_checked_and_fail_in_one_line(tmp_path):
    import sys

    from robosteer.diffusion.goals import generated_goals
    from robosteer.errors import RobosteerError

    frames = GoalEnv([1, 2], [0, 1], size=SIZE, resample="area").observe([0, 1])
    instr = ["put the red cube in the bin", "put the green cube in the bin"]
    mod = __name__
    assert np.array_equal(generated_goals(f"generator:{mod}:_same", frames, instr), frames)
    with pytest.raises(RobosteerError, match="returned shape"):
        generated_goals(f"generator:{mod}:_wrong_shape", frames, instr)
    with pytest.raises(RobosteerError, match="raised ValueError: model not loaded"):
        generated_goals(f"generator:{mod}:_raises", frames, instr)
    with pytest.raises(RobosteerError, match="cannot be loaded"):
        generated_goals("generator:no_such_module_x:fn", frames, instr)
    # a command that copies its input to its output is a valid (if useless) generator
    copy = f"command:{sys.executable} -c \"import shutil, sys; shutil.copy(sys.argv[1], sys.argv[2])\" {{input}} {{output}}"
    assert np.array_equal(generated_goals(copy, frames, instr), frames)
    with pytest.raises(RobosteerError, match="wrote no image"):
        generated_goals(f"command:{sys.executable} -c pass", frames, instr)
    with pytest.raises(RobosteerError, match="failed \\(exit 3\\)"):
        generated_goals(f"command:{sys.executable} -c \"import sys; sys.exit(3)\"", frames, instr)
