"""ManiSkill3 Permanence tasks: the same specs as MemTable, in physics (the sims extra; skipped without it)."""

import numpy as np
import pytest

pytest.importorskip("mani_skill")
pytestmark = pytest.mark.sim

from robosteer.envs.maniskill.permanence import BUTTON_H  # noqa: E402
from robosteer.envs.maniskill.vec_env import AdapterVecEnv  # noqa: E402
from robosteer.envs.memtable.spec import CONTAINER  # noqa: E402
from robosteer.envs.registry import get_task, resolve_tasks  # noqa: E402
from robosteer.planners import make_planner  # noqa: E402
from robosteer.rollout import RolloutConfig, rollout  # noqa: E402


def test_registered_beside_memtable_but_not_in_its_suites():
    t = get_task("maniskill/ButtonUnmaskSwap")
    assert t.simulator == "maniskill" and t.suite == "permanence"
    assert t.spec(20260601).instruction == get_task("ButtonUnmaskSwap").spec(20260601).instruction
    assert not any(n.startswith("maniskill/") for n in resolve_tasks("suite:all"))


def test_oracle_episode_succeeds_through_the_rollout_driver():
    res = rollout("maniskill/ButtonUnmaskSwap", [20260601], make_planner("oracle"),
                  RolloutConfig(oracle_stages=frozenset()))[0]
    assert res.success, (res.status, res.reason, [c.subgoal for c in res.calls])
    assert [c.subgoal.split()[0] for c in res.calls] == ["press", "pick", "place", "pick"]


def test_video_variant_plays_its_prologue_then_succeeds():
    env = AdapterVecEnv("maniskill/VideoUnmask")
    frames = env.reset([20260601])[0]
    assert len(frames) > 3 and all(f.video for f in frames) and frames[0].key and not frames[-1].key
    assert env.info(0)["stage_verb"] == "pick"  # no button: the video showed the reveal
    env.step({0: env.oracle_subgoal(0)})
    assert env.info(0)["success"], env.info(0)


def test_grounding_geometry_and_reveal_frames():
    env = AdapterVecEnv("maniskill/ButtonUnmask")
    frames = env.reset([20260602])[0]
    assert frames[0].image.shape == (256, 256, 3) and frames[0].key  # the reveal is on screen
    sg = env.oracle_subgoal(0)
    assert sg.verb == "press" and sg.obj == "button"
    pt = env.back_project(0, *sg.pixel_yx, BUTTON_H)
    true = env.eps[0].state.button_xy
    assert np.hypot(pt[0] - true[0], pt[1] - true[1]) < 0.01 and abs(pt[2] - BUTTON_H) < 0.01
    # projecting a world point and casting its pixel's ray back onto the same height returns the point
    y, x = env.project(0, 0.05, -0.1, 0.05)
    np.testing.assert_allclose(env.ray_plane(0, y, x, 0.05), [0.05, -0.1, 0.05], atol=1e-6)
    new = env.step({0: sg})[0]
    assert env.info(0)["stage"] == 1 and new and not new[-1].key  # pressed; the containers closed
    # the closed containers look alike: a pick's lookalikes are all of them
    assert len(env.lookalikes(0)) == sum(o.kind == CONTAINER for o in env.eps[0].spec.objects) == 3


def test_a_wrong_container_fails_the_episode():
    env = AdapterVecEnv("maniskill/ButtonUnmask")
    env.reset([20260603])
    env.step({0: env.oracle_subgoal(0)})
    target = env.oracle_subgoal(0).pixel_yx
    other = max(env.lookalikes(0), key=lambda p: np.hypot(p[0] - target[0], p[1] - target[1]))
    from robosteer.coords import Subgoal

    env.step({0: Subgoal("pick", "container", other[0], other[1], "pixel")})
    assert env.done(0) and env.info(0)["reason"] == "wrong container"


def test_tiny_sft_and_grpo_run_on_maniskill(tmp_path):
    from robosteer.rl.config import RLConfig
    from robosteer.rl.trainer import train_rl
    from robosteer.sft.dataset import build_dataset, load_dataset
    from robosteer.sft.config import preset
    from robosteer.sft.trainer import train_sft

    build_dataset(tmp_path / "data", ("maniskill/ButtonUnmask",), episodes_per_task=2, val_episodes_per_task=1)
    ds = load_dataset(tmp_path / "data")
    assert len(ds.train.rows) >= 2 and ds.train.frames.shape[1:] == (64, 64, 3)
    cfg = preset("quick", data=str(tmp_path / "data"), steps=4, batch_size=2, eval_every=4, save_every=4,
                 eval_rows=2, device="cpu")
    train_sft(cfg, tmp_path / "sft")
    rl = RLConfig(init=f"ckpt:{tmp_path / 'sft' / 'last'}", task="maniskill/ButtonUnmask", steps=1, group_size=2,
                  groups_per_step=1, max_groups_drawn=1, eval_every=0, save_every=1, device="cpu")
    res = train_rl(rl, tmp_path / "rl")
    assert res["step"] == 1 and res["groups_drawn"] == 1 and res["planner_calls"] > 0
