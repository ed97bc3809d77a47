"""The video planner as a component: its conditions, its folder, its data, its training run (resume equals
uninterrupted), batched sampling equal to one video at a time, and the bad inputs that must fail clearly."""

import json

import numpy as np
import pytest
import torch

pytest.importorskip("diffusers")

from robosteer.diffusion.config import VideoTrainConfig, video_preset
from robosteer.diffusion.data import collect_videos
from robosteer.diffusion.model import VideoPlanner, VideoSpec, resolve_model
from robosteer.diffusion.sample import SamplerSpec, generate
from robosteer.diffusion.train import train_video
from robosteer.envs.suites import get_suite
from robosteer.errors import RobosteerError

INSTR = ["press the button", "put the red cube in the bin"]


def tiny(**kw) -> VideoPlanner:
    torch.manual_seed(0)
    spec = VideoSpec(tasks=["press_button", "red_in_bin"], instructions=INSTR, frames=3, size=16, channels=(8, 16),
                     embed_dim=16, **kw)
    return VideoPlanner(spec).eval()


def frames(n: int, size: int = 16, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)


def test_condition_tokens_pool_and_drop():
    m = tiny()
    c = m.condition(INSTR, frames(2))
    x = torch.randn(2, 3, 3, 16, 16)
    with torch.no_grad():
        base = m(x, 50, c)
        assert base.shape == x.shape
        goal = m(x, 50, c.with_token(m.goal_embedding(frames(2, seed=1))))
        dropped = m(x, 50, c.unconditional())
        other_text = m(x, 50, m.condition(INSTR[::-1], frames(2)))
    assert not torch.allclose(base, goal)  # the appended goal token reaches the network
    assert not torch.allclose(base, dropped)
    assert not torch.allclose(base, other_text)
    # a dropped condition ignores both text and frame
    with torch.no_grad():
        d2 = m(x, 50, m.condition(INSTR[::-1], frames(2, seed=5)).unconditional())
    assert torch.allclose(dropped, d2, atol=1e-6)


def test_model_folder_round_trip(tmp_path):
    m = tiny()
    m.save(tmp_path / "m")
    back = VideoPlanner.load(tmp_path / "m")
    c = m.condition(INSTR, frames(2))
    x = torch.randn(2, 3, 3, 16, 16)
    with torch.no_grad():
        assert torch.equal(m(x, 30, c), back(x, 30, back.condition(INSTR, frames(2))))
    assert resolve_model(tmp_path / "m") == tmp_path / "m"
    with pytest.raises(RobosteerError, match="no video model"):
        resolve_model(tmp_path / "nothing")


@pytest.mark.parametrize("spec", [SamplerSpec("ddim"), SamplerSpec("bidir", lam=0.5, rho=1.0, goal_embed="backward"),
                                  SamplerSpec("vibid", cfg_scale=1.5, goal_embed="backward"),
                                  SamplerSpec("ddim", goal_embed="forward")])
def test_batched_sampling_equals_one_video_at_a_time(spec):
    m = tiny()
    spec.steps = 3
    fr, goals = frames(3), frames(3, seed=2)
    instr = [INSTR[0], INSTR[1], INSTR[0]]
    together = generate(m, instr, fr, spec, [11, 12, 13], goals=goals)
    alone = np.concatenate([generate(m, instr[i:i + 1], fr[i:i + 1], spec, [11 + i], goals=goals[i:i + 1])
                            for i in range(3)])
    assert together.shape == (3, 3, 16, 16, 3) and together.dtype == np.uint8
    assert np.abs(together.astype(int) - alone.astype(int)).max() <= 1  # float rounding at the uint8 edge


def test_bad_inputs_fail_with_one_line():
    m = tiny()
    with pytest.raises(RobosteerError, match="needs goal images"):
        generate(m, INSTR, frames(2), SamplerSpec("bidir"), [0, 1])
    with pytest.raises(RobosteerError, match="goal images must be"):
        generate(m, INSTR, frames(2), SamplerSpec("bidir"), [0, 1], goals=frames(2, size=32))
    with pytest.raises(RobosteerError, match="trained on 16x16"):
        m.condition(INSTR, frames(2, size=32))
    with pytest.raises(RobosteerError, match="not trained with"):
        m.condition(["open the door"], frames(1))
    with pytest.raises(RobosteerError, match="unknown sampler"):
        SamplerSpec("ddpm")
    with pytest.raises(RobosteerError, match="lambda must lie"):
        SamplerSpec("bidir", lam=1.5)
    with pytest.raises(RobosteerError, match="no CLIP checkpoint"):
        tiny(goal_encoder="clip:/nonexistent/clip")
    with pytest.raises(RobosteerError, match="unknown goal encoder"):
        VideoTrainConfig(goal_encoder="siglip")


def test_clip_goal_encoder_from_a_local_folder(tmp_path):
    transformers = pytest.importorskip("transformers")
    cfg = transformers.CLIPVisionConfig(hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                                        num_attention_heads=2, image_size=32, patch_size=8, projection_dim=24)
    torch.manual_seed(0)
    transformers.CLIPVisionModelWithProjection(cfg).save_pretrained(tmp_path / "clip")
    m = tiny(goal_encoder=f"clip:{tmp_path / 'clip'}")
    assert m.spec.embed_dim == 24
    e = m.goal_embedding(frames(3))
    assert e.shape == (3, 24)
    assert torch.allclose(e.norm(dim=-1), torch.ones(3), atol=1e-5)
    m.save(tmp_path / "m")
    saved = json.loads((tmp_path / "m" / "config.json").read_text())
    assert saved["goal_encoder"].startswith("clip:") and saved["embed_dim"] == 24
    back = VideoPlanner.load(tmp_path / "m")  # CLIP weights come from their own folder
    assert torch.allclose(back.goal_embedding(frames(3)), e, atol=1e-6)


def test_expert_videos_come_from_training_states_and_clips_end_on_the_goal():
    suite = get_suite("memtable")
    v = collect_videos(suite, [6, 1], 3, 16)
    assert v.episodes >= 4 and (v.state >= suite.train_start).all()
    assert v.frames.shape[1:] == (16, 16, 3)
    rows = v.clip_rows(np.arange(v.episodes), np.random.default_rng(0), 7)
    ends = v.start + v.length - 1
    assert (rows[:, -1] == ends).all() and (rows[:, 0] >= v.start).all()
    assert (np.diff(rows, axis=1) >= 0).all()
    with pytest.raises(RobosteerError, match="training states"):
        collect_videos(suite, [0], 1, 16, start=0)


def _cfg(**kw) -> VideoTrainConfig:
    return video_preset("quick", tasks="press_button,red_in_bin", episodes_per_task=2, size=16, channels="8,16",
                        embed_dim=16, frames=3, steps=6, batch=4, warmup=2, eval_every=3, save_every=3,
                        val_episodes=1, threads=1, **kw)


def test_killed_video_training_resumed_equals_uninterrupted(tmp_path):
    full = train_video(_cfg(), tmp_path / "full")
    assert full["step"] == 6
    part = train_video(_cfg(), tmp_path / "part", stop_after=3)
    assert part["step"] == 3
    train_video(_cfg(), tmp_path / "part", resume=True)
    a = VideoPlanner.load(tmp_path / "full" / "last").trainable_state()
    b = VideoPlanner.load(tmp_path / "part" / "last").trainable_state()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    la = [json.loads(x) for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert [r["loss/v"] for r in la] == [r["loss/v"] for r in lb]
    assert (tmp_path / "full" / "samples.png").exists()
    with pytest.raises(RobosteerError, match="already holds a run"):
        train_video(_cfg(), tmp_path / "full")
    with pytest.raises(RobosteerError, match="config differs"):
        train_video(_cfg(lr=5e-4), tmp_path / "full", resume=True)
