"""A user's own ManiSkill3 memory task (tests/user_maniskill_task.py: its own scene and an adapter) through every
command by name, ``--task module:Class`` and an installed entry point; bad adapters are one-line errors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mani_skill")
pytestmark = pytest.mark.sim

from robosteer.coords import Subgoal  # noqa: E402
from robosteer.errors import RobosteerError  # noqa: E402
from user_maniskill_task import RememberButton  # noqa: E402

TESTS = Path(__file__).parent
TASK = "user_maniskill_task:RememberButton"


def _cli(*args, path=()):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), *map(str, path), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "robosteer", *args], capture_output=True, text=True, env=env,
                          stdin=subprocess.DEVNULL)


def _ok(r):
    assert r.returncode == 0, r.stderr[-2000:]
    return r


def test_a_users_own_task_runs_oracle_memoryless_sft_rl_eval_and_render(tmp_path):
    seeds = ("--split", "test", "--episodes", "6")
    _ok(_cli("eval", "--task", TASK, "--planner", "oracle", *seeds, "--json", str(tmp_path / "oracle.json")))
    _ok(_cli("eval", "--task", TASK, "--planner", "memoryless", *seeds, "--json", str(tmp_path / "memoryless.json")))
    oracle = json.loads((tmp_path / "oracle.json").read_text())
    memoryless = json.loads((tmp_path / "memoryless.json").read_text())
    assert oracle["task"] == TASK and oracle["episodes"] == 6 and oracle["successes"] >= 5
    assert memoryless["successes"] < oracle["successes"]  # the marker is gone by the decision
    assert set(memoryless["failure_reasons"]) <= {"wrong button"}
    _ok(_cli("sft", "build", "--tasks", TASK, "--episodes", "3", "--val-episodes", "1", "--out", str(tmp_path / "data")))
    _ok(_cli("sft", "train", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "sft"), "--preset", "quick",
             "--steps", "4", "--batch-size", "2", "--eval-every", "4", "--save-every", "4", "--device", "cpu"))
    _ok(_cli("train", "--algo", "grpo", "--init", f"ckpt:{tmp_path / 'sft' / 'last'}", "--task", TASK, "--steps", "1",
             "-k", "2", "--groups", "1", "--max-groups-drawn", "1", "--eval-every", "0", "--save-every", "1",
             "--device", "cpu", "--out", str(tmp_path / "rl")))
    metrics = [json.loads(x) for x in (tmp_path / "rl" / "metrics.jsonl").read_text().splitlines() if x]
    assert any(m.get("step") == 1 for m in metrics)
    _ok(_cli("eval", "--task", TASK, "--planner", f"ckpt:{tmp_path / 'rl' / 'last'}", "--split", "test",
             "--episodes", "2", "--json", str(tmp_path / "tiny.json")))
    assert json.loads((tmp_path / "tiny.json").read_text())["episodes"] == 2
    _ok(_cli("render", "--task", TASK, "--seed", "20260601", "--out", str(tmp_path / "ep.gif")))
    assert (tmp_path / "ep.gif").stat().st_size > 1000


def test_an_installed_entry_point_registers_the_adapter_by_its_name(tmp_path):
    dist = tmp_path / "site" / "user_tasks-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: user-tasks\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[robosteer.tasks]\nRememberButton = {TASK}\n")
    r = _ok(_cli("tasks", path=[tmp_path / "site"]))
    assert "RememberButton" in r.stdout and "maniskill" in r.stdout
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), str(tmp_path / "site")])}
    r = subprocess.run([sys.executable, "-c", "import sys, robosteer; from robosteer.envs.registry import TASKS; "
                        "TASKS.names(); print('user_maniskill_task' in sys.modules)"], capture_output=True,
                       text=True, env=env)
    assert r.stdout.strip() == "False", r.stderr  # named, not imported, until a command names it
    r = _ok(_cli("eval", "--task", "RememberButton", "--planner", "oracle", "--split", "test", "--episodes", "1",
                 path=[tmp_path / "site"]))


class NoSuchEnv(RememberButton):
    env_id = "NoSuchScene-v9"

    def register_env(self):
        pass


class NoSuchCamera(RememberButton):
    camera = "side"


class OracleOffImage(RememberButton):
    def oracle(self, ep):
        return Subgoal("press", "button", 300.0, 10.0, "pixel")


def test_bad_adapters_are_one_line_errors():
    for task, msg in (("no_such_module_anywhere:X", "cannot import module 'no_such_module_anywhere'"),
                      ("user_maniskill_task:Nope", "has no 'Nope' (its task adapters: RememberButton)"),
                      ("user_maniskill_task:ENV_ID", "is not a task adapter"),
                      ("test_maniskill_adapter:NoSuchEnv", "ManiSkill does not know env id 'NoSuchScene-v9'"),
                      ("test_maniskill_adapter:NoSuchCamera", "no camera 'side' (its sensors: overhead)"),
                      ("test_maniskill_adapter:OracleOffImage", "outside the 256x256 image")):
        r = _cli("eval", "--task", task, "--planner", "oracle", "--episodes", "1")
        assert r.returncode == 2 and msg in r.stderr, (task, r.stderr[-1500:])
        assert r.stderr.strip().count("\n") == 0, r.stderr


def test_the_adapter_env_is_the_subgoal_level_interface():
    from robosteer.envs.maniskill.vec_env import AdapterVecEnv
    from robosteer.envs.registry import get_task

    assert get_task(TASK).simulator == "maniskill" and get_task(TASK).name == TASK
    env = AdapterVecEnv(TASK)
    frames = env.reset([20260601, 20260602])
    assert [f.key for f in frames[0]][:2] == [True, True] and not frames[0][-1].key  # the marker, then gone
    assert frames[0][0].image.shape == (256, 256, 3)
    looks = env.lookalikes(0)
    sg = env.oracle_subgoal(0)
    assert len(looks) == 2 and min(abs(y - sg.a) + abs(x - sg.b) for y, x in looks) < 2
    env.step({0: sg})
    assert env.info(0)["success"] and env.done(0) and not env.done(1)
    looks1 = env.lookalikes(1)
    sg1 = env.oracle_subgoal(1)
    wrong = max(looks1, key=lambda p: abs(p[0] - sg1.a) + abs(p[1] - sg1.b))
    env.step({1: Subgoal("press", "button", wrong[0], wrong[1], "pixel")})
    assert env.done(1) and env.info(1)["reason"] == "wrong button"
    with pytest.raises(RobosteerError, match="not a ManiSkill3 task adapter"):
        AdapterVecEnv("ButtonUnmaskSwap")


def test_the_adapter_runs_in_env_worker_processes_as_in_this_one():
    from robosteer.planners import make_planner
    from robosteer.rollout import RolloutConfig, rollout

    seeds = [20260601, 20260602, 20260603]
    here = rollout(TASK, seeds, make_planner("memoryless"), RolloutConfig())
    procs = rollout(TASK, seeds, make_planner("memoryless"), RolloutConfig(procs=2))
    assert [(r.success, r.steps, r.reason) for r in here] == [(r.success, r.steps, r.reason) for r in procs]
