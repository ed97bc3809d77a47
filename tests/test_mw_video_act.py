"""MetaWorld's video-to-action (AVDC's recipe): the camera model, the rigid fit, the flow, the plan from a video,
the controller and the evaluation grid."""

import numpy as np
import pytest

from robosteer.diffusion.mw_act import WaypointController, WaypointPlan, apply, fit_rigid, rotation, transform
from robosteer.envs.metaworld import Camera


def _camera() -> Camera:
    # a camera 1 m in front of the origin looking at it down its -z axis, tilted a little
    rot = rotation(np.array([0.3, -0.2, 0.1]))
    pos = rot @ np.array([0.0, 0.0, 1.0])
    return Camera(pos, rot, 55.0, 64)


def test_camera_pixels_and_back_are_the_same_points():
    cam = _camera()
    pts = np.random.default_rng(0).normal(0, 0.05, (20, 3))
    uv, d = cam.to_pixels(pts)
    assert np.allclose(cam.from_pixels(uv, d), pts, atol=1e-9)
    # the point the camera looks at is the frame's centre
    uv0, d0 = cam.to_pixels(np.zeros((1, 3)))
    assert np.allclose(uv0, 31.5) and np.isclose(d0[0], 1.0)


def test_rigid_fit_recovers_a_known_motion_and_rejects_outliers():
    cam = _camera()
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.03, 0.03, (200, 3))
    true = transform(np.array([0.0, 0.0, 0.15, 0.02, -0.015, 0.0]), pts.mean(0))
    true[:3, 3] -= cam.rot[:, 2] * (cam.rot[:, 2] @ true[:3, 3])  # motion the view sees: none along the ray
    uv = cam.to_pixels(apply(true, pts))[0]
    bad = rng.random(200) < 0.2
    uv[bad] += rng.uniform(-6, 6, (bad.sum(), 2))
    t, inl = fit_rigid(cam, pts, uv, np.random.default_rng(2))
    assert inl[~bad].mean() > 0.95 and inl[bad].mean() < 0.2
    c = pts.mean(0)
    assert np.linalg.norm(apply(t, c[None]) - apply(true, c[None])) < 2e-3
    # no motion: the identity
    t0, inl0 = fit_rigid(cam, pts, cam.to_pixels(pts)[0], np.random.default_rng(3))
    assert inl0.all() and np.allclose(t0, np.eye(4), atol=1e-6)


def test_optical_flow_reads_a_shift():
    pytest.importorskip("cv2")
    from robosteer.diffusion.mw_act import optical_flow

    rng = np.random.default_rng(0)
    base = np.kron(rng.integers(0, 255, (20, 20, 3)), np.ones((4, 4, 1))).astype(np.uint8)  # 80 px of 4 px blocks
    a, b = base[8:72, 8:72], base[8:72, 6:70]  # b: the content moved 2 px to the right
    fl = optical_flow(np.stack([a, b]))
    assert fl.shape == (1, 64, 64, 2)
    assert abs(np.median(fl[0, 16:48, 16:48, 0]) - 2.0) < 0.3 and abs(np.median(fl[0, 16:48, 16:48, 1])) < 0.3


def test_controller_goes_above_then_down_then_along_the_subgoals():
    plan = WaypointPlan(np.array([0.0, 0.6, 0.05]), [np.array([0.0, 0.7, 0.05]), np.array([0.0, 0.8, 0.05])],
                        "grasp", "test")
    c = WaypointController(plan)
    a = c.act(np.array([0.2, 0.4, 0.2]))  # far: towards the point above the grasp, gripper open
    assert a[0] < 0 and a[1] > 0 and a[3] < 0 and np.abs(a).max() <= 1.0
    a = c.act(np.array([0.0, 0.6, 0.25]))  # above it: down
    assert a[2] < 0 and abs(a[0]) < 1e-9
    a = c.act(np.array([0.0, 0.6, 0.06]))  # at it: close and hold
    assert c.grasped and a[3] > 0
    a = c.act(np.array([0.0, 0.6, 0.05]))  # then the first subgoal
    assert a[1] > 0 and a[3] > 0
    c.act(np.array([0.0, 0.69, 0.05]))  # within 4 cm of the first: on to the last
    assert len(c.subgoals) == 1 and np.allclose(c.subgoals[0], [0.0, 0.8, 0.05])


# ---- with MetaWorld ----------------------------------------------------------------------------------------------

def _mw():
    pytest.importorskip("metaworld")
    pytest.importorskip("cv2")
    from robosteer.envs.metaworld import MetaWorldEnv

    return MetaWorldEnv


@pytest.mark.sim
@pytest.mark.parametrize("task", ["button-press-v3", "door-open-v3", "assembly-v3"])
def test_depth_and_mask_put_the_object_where_metaworld_says_it_is(task):
    env = _mw()(task, "corner", 64)
    try:
        obs, _ = env.reset(3)
        depth, mask = env.depth_and_mask()
        assert mask.sum() >= 3 and depth.shape == (64, 64)
        rows, cols = np.nonzero(mask)
        pts = env.camera_model().from_pixels(np.stack([cols, rows], 1).astype(float), depth[rows, cols])
        assert np.linalg.norm(pts.mean(0) - obs["state"][4:7]) < 0.03
    finally:
        env.close()


@pytest.mark.sim
def test_a_still_video_plans_no_motion_and_the_expert_video_is_tracked_in_the_frame():
    from robosteer.diffusion.mw_act import bilinear, optical_flow, plan_from_video
    from robosteer.envs.metaworld import expert_policy, run_episode

    env = _mw()("button-press-v3", "corner", 64)
    try:
        ep = run_episode(env, 0, expert_policy(env), keep_frames=True)
        frames = np.stack(ep.frames)
        obs, _ = env.reset(0)
        plan = plan_from_video(env, np.repeat(frames[:1], 8, axis=0), np.random.default_rng(0))
        assert plan.valid and len(plan.subgoals) == 7
        raw = np.array(plan.subgoals) + np.array([0, 0, 0.03])  # push mode lowers the subgoals
        assert np.abs(raw - raw[0]).max() < 5e-3
        # the mask's pixels carried along the expert video's flow end where the button is pressed to
        idx = np.linspace(0, len(frames) - 1, 8).astype(int)
        depth, mask = env.depth_and_mask()
        rows, cols = np.nonzero(mask)
        uv = np.stack([cols, rows], 1).astype(float)
        for fl in optical_flow(frames[idx]):
            uv = uv + bilinear(fl, uv)
        run_episode(env, 0, expert_policy(env))  # the env now at the expert's last state
        end = env.camera_model().to_pixels(env.env.unwrapped.data.geom_xpos[[env.object_geom()]])[0]
        assert np.linalg.norm(uv.mean(0) - end[0]) < 2.0
        # no object in view: no plan, counted invalid
        env.reset(0)
        env.depth_and_mask = lambda size=None: (depth, np.zeros_like(mask))
        bad = plan_from_video(env, frames[idx], np.random.default_rng(0))
        assert not bad.valid and "not in view" in bad.reason
    finally:
        env.close()


@pytest.mark.sim
def test_the_metaworld_grid_runs_with_the_expert_video_and_with_a_model(tmp_path):
    _mw()
    pytest.importorskip("diffusers")
    from robosteer.diffusion.config import video_preset
    from robosteer.diffusion.evaluate import evaluate_video_metaworld
    from robosteer.diffusion.model import VideoPlanner
    from robosteer.diffusion.sample import SamplerSpec
    from robosteer.diffusion.train import train_video
    from robosteer.errors import RobosteerError

    res = evaluate_video_metaworld(None, ["button-press-v3"], [0, 1], SamplerSpec(), cameras=("corner",),
                                   expert_video=True, max_steps=150)
    assert res["planner"] == "expert-video" and res["episodes"] == 2
    assert [e["seed"] for e in res["tasks"][0]["per_episode"]] == ["0/corner", "1/corner"]
    assert res["tasks"][0]["cameras"]["corner"]["episodes"] == 2 and res["valid_episodes"] == 2
    cfg = video_preset("quick", env="metaworld", tasks="button-press-v3", cameras="corner", episodes_per_task=1,
                       size=32, channels="8,16", embed_dim=16, frames=3, steps=2, batch=2, warmup=1, val_episodes=0,
                       threads=1, max_steps=150)
    train_video(cfg, tmp_path / "v")
    m = VideoPlanner.load(tmp_path / "v" / "last")
    full = evaluate_video_metaworld(m, ["button-press-v3"], [0], SamplerSpec(steps=2), cameras=("corner2",),
                                    replan="full", max_steps=60)
    ep = full["tasks"][0]["per_episode"][0]
    assert ep["seed"] == "0/corner2" and 1 <= ep["videos"] <= 6 and len(ep["plans"]) == ep["videos"]
    with pytest.raises(RobosteerError, match="0..49"):
        evaluate_video_metaworld(m, ["button-press-v3"], [60], SamplerSpec(), cameras=("corner",))
    with pytest.raises(RobosteerError, match="not trained on"):
        evaluate_video_metaworld(m, ["door-open-v3"], [0], SamplerSpec(), cameras=("corner",))
    with pytest.raises(RobosteerError, match="needs goal frames"):
        evaluate_video_metaworld(m, ["button-press-v3"], [0], SamplerSpec("bidir"), cameras=("corner",))


@pytest.mark.sim
def test_the_expert_looks_ahead_and_leaves_the_episode_as_it_was():
    from robosteer.envs.metaworld import expert_policy

    env = _mw()("door-open-v3", "corner", 32)
    try:
        obs, _ = env.reset(4)
        act = expert_policy(env)
        for _ in range(10):
            obs, *_ = env.step(act(obs))
        ok, frames = env.expert_lookahead()
        assert ok and frames.shape[1:] == (32, 32, 3) and np.array_equal(frames[0], obs["image"])
        ok8, eight = env.expert_lookahead(frames=8)  # the same frames, 8 of them evenly spaced
        assert ok8 and len(eight) == 8
        assert np.array_equal(eight, frames[np.linspace(0, len(frames) - 1, 8).astype(int)])
        after = [env.step(act(obs))[0] for _ in range(1)][0]
        env.reset(4)
        o = env.reset(4)[0]
        for _ in range(10):
            o, *_ = env.step(act(o))
        again = env.step(act(o))[0]
        assert np.allclose(after["state"], again["state"]) and np.array_equal(after["image"], again["image"])
        assert env.steps == 11
    finally:
        env.close()


@pytest.mark.sim
def test_video_eval_runs_the_expert_video_grid_from_the_command_line(tmp_path):
    import json
    import subprocess
    import sys

    _mw()
    out = tmp_path / "grid.json"
    p = subprocess.run([sys.executable, "-m", "robosteer", "video", "eval", "--expert-video", "--task",
                        "button-press-v3", "--seeds", "0-0", "--cameras", "corner3", "--max-steps", "120",
                        "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["env"] == "metaworld" and r["episodes"] == 1 and r["cameras"] == ["corner3"]
    assert set(r["tasks"][0]["cameras"]) == {"corner3"} and r["tasks"][0]["per_episode"][0]["seed"] == "0/corner3"
    bad = subprocess.run([sys.executable, "-m", "robosteer", "video", "eval", "--expert-video", "--task",
                          "button-press-v3", "--cameras", "corner9"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "unknown MetaWorld camera 'corner9'" in bad.stderr


def test_a_metaworld_suite_is_named_without_the_simulator(monkeypatch):
    from robosteer.envs import metaworld
    from robosteer.envs.suites import get_suite
    from robosteer.errors import RobosteerError

    monkeypatch.setattr(metaworld, "installed", lambda: False)
    suite = get_suite("metaworld", tasks=("button-press-v3", "door-open-v3"))  # videos train where it is absent
    assert suite.instructions == ("button press", "door open")
    with pytest.raises(RobosteerError, match="not a MetaWorld task name"):
        get_suite("metaworld", tasks=("Button Press",))


@pytest.mark.sim
def test_sim_goal_frames_render_only_the_last_frame_and_equal_the_recorded_ones():
    _mw()
    from robosteer.diffusion.data import record_episodes
    from robosteer.diffusion.goals import sim_goals
    from robosteer.envs.suites import get_suite

    suite = get_suite("metaworld", tasks=("button-press-v3",), camera="corner2", image_size=32, max_steps=150)
    goals = sim_goals(suite, [0, 0], [0, 1], 32, camera="corner2")
    env = suite.make_env([0, 0], [0, 1], frame_size=32, camera="corner2")
    try:
        recorded = [fr[-1] for _ok, fr in record_episodes(env, suite.expert(env))]
    finally:
        env.close()
    assert goals.shape == (2, 32, 32, 3) and np.array_equal(goals, np.stack(recorded))
