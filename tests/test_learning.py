"""Learning checks: small seeded runs whose outcome a broken implementation (a sign flipped, a step skipped, the
gradient detached) cannot reach. Each states its margin; the figures in the comments are this suite's own runs
on a 2-core CPU with one torch thread."""

import json

import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def random_planner(tmp_path_factory):
    """A random-weight tiny planner with grammar-constrained decoding."""
    from robosteer.planners.tiny import TinyConfig, TinyPlanner

    d = tmp_path_factory.mktemp("learn") / "init"
    TinyPlanner(TinyConfig(d_model=32, n_layers=1, n_heads=2, constrained=True, max_new_tokens=40)).save(d)
    return d


def _rl(init, algo, steps, **kw):
    from robosteer.rl.config import RLConfig

    # easy RouteStick: the oracle picks the stick, the planner chooses the gate to carry it through. A random
    # planner often aims at the wall; aiming at either gate is learnable without memory, so groups have mixed
    # rewards and the reward can rise within a minute of training.
    base = dict(init=f"ckpt:{init}", task="RouteStick", difficulty="easy", temperature=1.0, algo=algo, steps=steps,
                group_size=8, groups_per_step=4, max_groups_drawn=8, eval_every=0, save_every=steps, device="cpu",
                lr=1e-2, seed=3, threads=1)
    return RLConfig(**{**base, **kw})


def _val_progress(planner_dir) -> float:
    """Mean progress on 128 validation seeds of easy RouteStick, sampled at temperature 1 with fixed sampling
    seeds (the same draws before and after training, so the comparison is paired)."""
    from robosteer.envs.registry import SPLITS
    from robosteer.planners.base import load_planner
    from robosteer.rollout import RolloutConfig, rollout

    lo, _ = SPLITS["val"]
    res = rollout("RouteStick", list(range(lo, lo + 128)), load_planner(str(planner_dir)),
                  RolloutConfig(sample=True, temperature=1.0), difficulty="easy", sample_seeds=list(range(128)))
    return float(np.mean([r.progress for r in res]))


def _metrics(run):
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_grpo_raises_the_reward_on_held_out_seeds(random_planner, tmp_path):
    from robosteer.rl.trainer import train_rl

    train_rl(_rl(random_planner, "grpo", 60), tmp_path / "grpo")
    ms = _metrics(tmp_path / "grpo")
    assert sum(m["optimizer_stepped"] for m in ms) >= 50  # nearly every step kept a mixed group
    train_first = np.mean([r for m in ms[:10] for r in m["rewards"]])
    train_last = np.mean([r for m in ms[-10:] for r in m["rewards"]])
    before, after = _val_progress(random_planner), _val_progress(tmp_path / "grpo" / "last")
    assert train_last > train_first + 0.05, (train_first, train_last)
    assert after > before + 0.06, (before, after)  # 0.328 -> 0.458 here


@pytest.mark.slow
def test_ppo_value_loss_falls_against_a_frozen_value_head(random_planner, tmp_path):
    """The same episodes (policy learning rate 1e-9) with the value head learning and with it frozen (its
    learning rate 1e-9): only the learning head's squared error falls."""
    from robosteer.rl.trainer import train_rl

    runs = {}
    for name, vlr in (("learning", 3e-3), ("frozen", 1e-9)):
        train_rl(_rl(random_planner, "ppo", 10, task="ButtonUnmaskSwap", difficulty=None, group_size=4,
                     groups_per_step=2, lr=1e-9, value_lr=vlr), tmp_path / name)
        runs[name] = _metrics(tmp_path / name)
    assert [m["rewards"] for m in runs["learning"]] == [m["rewards"] for m in runs["frozen"]]
    assert all(m["optimizer_stepped"] == 1 for m in runs["learning"])
    learning, frozen = ([m["value_loss"] for m in runs[n][-5:]] for n in ("learning", "frozen"))
    assert runs["learning"][0]["value_loss"] == runs["frozen"][0]["value_loss"]  # the same head at step 1
    assert np.mean(learning) < 0.4 * np.mean(frozen), (learning, frozen)  # 0.030 against 0.188 here


def test_video_training_lowers_the_held_out_v_loss(tmp_path):
    pytest.importorskip("diffusers")
    from robosteer.diffusion.config import VideoTrainConfig
    from robosteer.diffusion.schedule import make_scheduler
    from robosteer.diffusion.train import _videos, build_model, train_video, validation_loss

    cfg = VideoTrainConfig(tasks="press_button,red_in_bin", episodes_per_task=4, val_episodes=2, size=16,
                           channels="8,16", embed_dim=16, frames=3, steps=150, batch=8, warmup=5, lr=3e-3,
                           eval_every=150, save_every=150, threads=1)
    train_video(cfg, tmp_path / "v")
    suite = cfg.make_suite()
    tasks = suite.parse_tasks(cfg.tasks)
    _, val = _videos(cfg, tmp_path / "v", suite, tasks, False)  # the run's held-out clips, read back
    torch.manual_seed(0)
    untrained = build_model(cfg, suite, tasks)
    before = validation_loss(untrained, make_scheduler(untrained.spec.train_steps), cfg, val,
                             {t: i for i, t in enumerate(tasks)}, torch.device("cpu"))
    after = _metrics(tmp_path / "v")[-1]["eval/v_loss"]
    assert after < 0.6 * before, (before, after)  # 0.231 -> 0.097 here
