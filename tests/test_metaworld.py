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


def test_seed_blocks_give_new_layouts_and_block_zero_is_mt1_seed_zero():
    """Seeds 0-49 are the variations gymnasium's MT1 draws with seed 0; seed 50 on are further blocks of 50
    (``metaworld.MT1(task, seed=block)``), so a training seed never shares an evaluation seed's layout."""
    import gymnasium as gym
    from metaworld.wrappers import RandomTaskSelectWrapper

    from robosteer.envs.metaworld import variations

    env = MetaWorldEnv("button-press-v3", "corner", image_size=32, render=False)
    try:
        first = {s: env.reset(s)[0]["state"] for s in (0, 1, 50, 51)}
        again = env.reset(50)[0]["state"]
    finally:
        env.close()
    np.testing.assert_array_equal(first[50], again)
    assert np.abs(first[0] - first[50]).max() > 1e-3 and np.abs(first[1] - first[51]).max() > 1e-3
    g = gym.make("Meta-World/MT1", env_name="button-press-v3", seed=0, disable_env_checker=True)
    w = g
    while not isinstance(w, RandomTaskSelectWrapper):
        w = w.env
    assert [t.data for t in w.tasks] == [t.data for t in variations("button-press-v3", 0)]
    g.close()
    with pytest.raises(RobosteerError, match=">= 0"):
        MetaWorldEnv("button-press-v3", render=False).reset(-1)


@pytest.mark.parametrize("camera", ["corner", "corner3"])
def test_projected_scene_points_land_on_the_button_and_move_with_the_gripper(camera):
    """The keypoint targets: MuJoCo's pinhole projection, rows mirrored as the upright frames are. The
    button-press task's button is red: the pixel under its projected point is red from two cameras (one of
    them, corner3, would land on the table if the rows were not mirrored)."""
    env = MetaWorldEnv("button-press-v3", camera, image_size=128)
    try:
        obs, _ = env.reset(3)
        pts = env.scene(obs["state"])
        assert pts.shape == (3, 2) and np.abs(pts).max() < 1
        y, x = np.round((pts[0] + 1) / 2 * 127).astype(int)
        r, g, b = obs["image"][y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).astype(int).mean(0)
        assert r > g + 60 and r > b + 60, (r, g, b)
        pol = expert_policy(env)
        for _ in range(15):
            obs, *_ = env.step(pol(obs))
        assert np.abs(env.scene(obs["state"])[2] - pts[2]).max() > 0.02  # the gripper's point moved
        np.testing.assert_allclose(env.scene(obs["state"])[0], pts[0], atol=5e-3)  # the button barely settles
    finally:
        env.close()


def test_the_frozen_vla_lever_clones_evaluates_and_steers_on_metaworld(tmp_path):
    """``vla bc --suite metaworld`` on the scripted expert's demonstrations (training seeds 50 on, keypoints
    supervised by the projected object, goal and gripper), the folder's suite read back by the evaluator
    (per-episode keys on evaluation seeds) and by GRPO, which draws training seeds only."""
    pytest.importorskip("transformers")
    import json

    from robosteer.vla.bc import train_bc
    from robosteer.vla.config import BCConfig, VLATrainConfig
    from robosteer.vla.evaluate import evaluate_policy
    from robosteer.vla.policy import VLAPolicy
    from robosteer.envs.suites import suite_of
    from robosteer.vla.trainer import draw_episodes, read_metrics, train_pool, train_vla

    cfg = BCConfig(suite="metaworld", tasks="button-press-v3", demos_per_task=2, steps=3, batch=16, hidden=32,
                   layers=1, heads=2, keypoints=4, max_steps=80, eval_trials=0)
    info = train_bc(cfg, tmp_path / "pol", progress=False)
    assert info["demos"] == 2 and info["rows"] > 100 and len(info["heldout_nll_per_dim"]) == 4
    suite = suite_of(tmp_path / "pol")
    assert suite.name == "metaworld" and suite.tasks == ("button-press-v3",) and suite.max_steps == 80
    pol = VLAPolicy.load(tmp_path / "pol")
    assert pol.action_dim == 4
    res = evaluate_policy(pol, [0], [0, 1], 1, suite=suite)
    assert res["episodes"] == 2 and set(res["tasks"][0]["outcomes"]) == {"0/0", "1/0"}
    assert res["tasks"][0]["instruction"] == "button press" and res["suite"] == "metaworld"
    tc = VLATrainConfig(policy=str(tmp_path / "pol"), steps=1, rollouts=2, dynamic_sampling=False, save_every=1)
    drawn = draw_episodes(tc, train_pool(tc), np.random.default_rng(0))
    assert all(t == 0 and 50 <= s <= 949 for t, s, _ in drawn)
    train_vla(tc, tmp_path / "run")
    m = read_metrics(tmp_path / "run")[-1]
    assert m["episodes_drawn"] == 2 and m["optimizer_stepped"] == 1  # dynamic sampling off: the group is kept
    from safetensors.torch import load_file

    (rewards,) = m["rewards"]  # one group of the two episodes
    prompt = load_file(str(tmp_path / "run" / "last" / "module.safetensors"))
    moved = any(float(v.abs().max()) > 0 for v in prompt.values())  # the soft prompt starts at zero
    if len(set(rewards)) == 1:  # equal rewards: zero advantages, a zero gradient, the prompt stays at zero
        assert m["grad_norm"] == 0.0 and not moved, (rewards, m["grad_norm"])
    else:
        assert m["grad_norm"] > 0 and moved
    assert json.loads((tmp_path / "pol" / "suite.json").read_text())["camera"] == "corner"


def test_frames_stay_right_with_envs_of_other_tasks_alive():
    """gymnasium makes a viewer's GL context current only when it creates it: an env rendering after another
    task's env was built must switch to its own context, or it draws with the other's meshes."""
    a = MetaWorldEnv("button-press-v3", "corner", image_size=64)
    try:
        first = a.reset(0)[0]["image"]
        b = MetaWorldEnv("plate-slide-v3", "corner", image_size=64)
        try:
            b.reset(0)
            np.testing.assert_array_equal(a.reset(0)[0]["image"], first)
        finally:
            b.close()
    finally:
        a.close()


def test_video_planner_trains_on_metaworld_expert_videos_from_several_cameras(tmp_path):
    pytest.importorskip("diffusers")
    from robosteer.diffusion.config import video_preset
    from robosteer.diffusion.data import Videos
    from robosteer.diffusion.model import VideoPlanner
    from robosteer.diffusion.sample import SamplerSpec, generate
    from robosteer.diffusion.train import train_video

    cfg = video_preset("quick", env="metaworld", tasks="button-press-v3", cameras="corner,corner2", episodes_per_task=1,
                       size=16, channels="8,16", embed_dim=16, frames=3, steps=2, batch=2, warmup=1, val_episodes=0,
                       threads=1, max_steps=150)
    train_video(cfg, tmp_path / "v")
    v = Videos.load(tmp_path / "v" / "videos.npz")
    assert v.episodes == 2 and sorted(v.camera.tolist()) == [0, 1] and (v.state >= 50).all()
    m = VideoPlanner.load(tmp_path / "v" / "last")
    assert m.spec.env == "metaworld" and m.spec.cameras == ["corner", "corner2"]
    out = generate(m, [m.spec.instructions[0]], v.frames[v.start[:1]], SamplerSpec("ddim", steps=2), [0])
    assert out.shape == (1, 3, 16, 16, 3)
