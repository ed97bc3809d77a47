"""MetaWorld v3 through robosteer's control-level wrapper (the sims extra; skipped where it is not installed)."""

import numpy as np
import pytest

pytest.importorskip("metaworld")
pytestmark = pytest.mark.sim

from robosteer.envs.metaworld import CAMERAS, MetaWorldEnv, evaluate_grid, expert_policy, run_episode  # noqa: E402
from robosteer.errors import RobosteerError  # noqa: E402


def test_expert_succeeds_and_frames_are_upright_copies_of_the_render():
    env = MetaWorldEnv("button-press-v3", "corner", image_size=64)
    try:
        obs, _ = env.reset(0)
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8 and obs["state"].shape == (39,)
        raw = env.env.render()
        np.testing.assert_array_equal(obs["image"], raw[::-1])  # flipped vertically, nothing else
        ep = run_episode(env, 0, expert_policy(env), keep_frames=True)
        assert ep.success and ep.steps < 500 and len(ep.frames) == ep.steps + 1
        np.testing.assert_array_equal(env.goal_frame(0), ep.frames[-1])  # the goal frame: the expert's last
    finally:
        env.close()


def test_a_seed_is_the_same_episode_whatever_ran_before():
    env = MetaWorldEnv("door-open-v3", "corner2", image_size=32)
    other = MetaWorldEnv("door-open-v3", "corner2", image_size=32)
    try:
        a, _ = env.reset(3)
        env.step(np.ones(4))
        b, _ = env.reset(5)
        c, _ = env.reset(3)
        d, _ = other.reset(3)
        np.testing.assert_array_equal(a["state"], c["state"])
        np.testing.assert_array_equal(a["image"], c["image"])
        np.testing.assert_array_equal(a["state"], d["state"])
        assert np.abs(a["state"] - b["state"]).max() > 1e-3  # another seed is another goal variation
    finally:
        env.close(), other.close()


def test_grid_without_frames_and_errors():
    res = evaluate_grid(["assembly-v3"], cameras=CAMERAS, seeds=[0, 1], render=False)
    r = res["tasks"]["assembly-v3"]
    assert r["episodes"] == 6 and r["success_rate"] == 1.0 and len(res["episodes"]) == 6
    with pytest.raises(RobosteerError, match="did you mean 'door-open-v3'"):
        MetaWorldEnv("door-opn-v3")
    with pytest.raises(RobosteerError, match="camera"):
        MetaWorldEnv("door-open-v3", camera="corner9")
    with pytest.raises(RobosteerError, match="reset"):
        MetaWorldEnv("door-open-v3").step(np.zeros(4))


def test_a_batch_of_metaworld_episodes_runs_through_the_vla_rollouts():
    """MetaWorld in the shape the frozen-VLA code steps: the scripted experts record demonstrations through
    run_expert (their success within the budget), and a 4-D tiny VLA with a soft prompt attached drives
    run_policy; each episode equals the same seed run alone."""
    pytest.importorskip("transformers")
    import torch

    from robosteer.envs.metaworld import MetaWorldBatch, MetaWorldBatchExpert, instruction
    from robosteer.vla.action_tokenizer import ActionStats
    from robosteer.vla.modules import make_module
    from robosteer.vla.policy import TinyVLASpec, VLAPolicy, build_tiny_vla
    from robosteer.vla.rollout import run_expert, run_policy

    tasks, seeds = ["button-press-v3", "button-press-v3", "reach-v3"], [0, 1, 2]
    env = MetaWorldBatch(tasks, seeds, image_size=64, max_steps=150)
    try:
        ep = run_expert(env, MetaWorldBatchExpert(env))
    finally:
        env.close()
    assert ep.success.all() and len(ep.frames) == int(ep.steps.sum()) and ep.frames[0].shape == (64, 64, 3)
    assert np.stack(ep.actions).shape[1] == 4 and instruction("button-press-v3") == "button press"

    model, tok = build_tiny_vla([instruction(t) for t in tasks], TinyVLASpec(hidden=32, layers=1, heads=2,
                                                                             action_dim=4, keypoints=8))
    pol = VLAPolicy(model, tok, ActionStats([-1.0] * 3 + [0.0], [1.0] * 4, [True] * 3 + [False]))
    mod = make_module("soft_prompt", pol, k=4)
    try:
        with torch.no_grad():
            mod.phi.normal_()
        batch = MetaWorldBatch(tasks, seeds, image_size=64, max_steps=6)
        out = run_policy(batch, pol, [5, 6, 7], record=True)
        batch.close()
        alone = MetaWorldBatch(tasks[1:2], seeds[1:2], image_size=64, max_steps=6)
        one = run_policy(alone, pol, [6], record=True)
        alone.close()
    finally:
        mod.detach()
    assert out.steps.tolist() == [6, 6, 6] and len(out.tokens) == 18
    rows = [i for i, e in enumerate(out.row_episode) if e == 1]
    np.testing.assert_array_equal(np.stack([out.tokens[i] for i in rows]), np.stack(one.tokens))
