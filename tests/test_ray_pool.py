"""Rollouts with the envs in Ray workers and the planner here: the same episodes as the local driver."""

import numpy as np
import pytest
import torch

pytest.importorskip("ray")

from robosteer.planners import make_planner  # noqa: E402
from robosteer.planners.tiny import TinyPlanner  # noqa: E402
from robosteer.rollout import RolloutConfig, RolloutStats, rollout  # noqa: E402


def _summary(results, record):
    return ([(r.seed, r.success, r.status, r.steps, [c.output for c in r.calls]) for r in results],
            [[c.token_ids for _, c in rec] for rec in record])


def test_ray_workers_give_the_local_episodes_for_the_same_seeds():
    pl = TinyPlanner(d_model=32, n_layers=1, max_new_tokens=12)
    seeds = list(range(20260601, 20260607))
    sample_seeds = [11, 12, 13, 14, 15, 16]
    out = {}
    for workers in (0, 2):
        rec: list = []
        done: list = []
        stats = RolloutStats()
        res = rollout("ButtonUnmaskSwap", seeds, pl, RolloutConfig(sample=True, workers=workers), record=rec,
                      sample_seeds=sample_seeds, stats=stats, on_done=done.append)
        out[workers] = (_summary(res, rec), stats.env_steps, sorted(r.seed for r in done))
    assert out[0][0] == out[2][0]  # episodes, outputs, sampled token ids
    assert out[0][1] == out[2][1] > 0  # env steps
    assert out[0][2] == out[2][2] == seeds  # every episode streamed back once


def test_rl_steps_the_same_with_ray_workers(tmp_path):
    import json

    from robosteer.rl.config import RLConfig
    from robosteer.rl.trainer import train_rl

    init = tmp_path / "init"
    # grammar-constrained (every output well-formed); PPO, whose value baseline gives every call an advantage
    # even when a random planner's group rewards are all equal, so the steps really move the weights
    TinyPlanner(d_model=32, n_layers=1, n_heads=2, max_new_tokens=40, constrained=True).save(init)
    params, metrics = {}, {}
    for workers in (0, 2):
        cfg = RLConfig(algo="ppo", init=f"ckpt:{init}", task="ButtonUnmaskSwap", steps=2, group_size=2,
                       groups_per_step=2, max_groups_drawn=3, eval_every=0, save_every=1, device="cpu", lr=1e-3,
                       workers=workers)
        torch.manual_seed(0)  # the value head's initialization
        res = train_rl(cfg, tmp_path / f"rl{workers}")
        assert res["step"] == 2
        params[workers] = TinyPlanner.load(tmp_path / f"rl{workers}" / "last").model.state_dict()
        lines = [json.loads(x) for x in (tmp_path / f"rl{workers}" / "metrics.jsonl").read_text().splitlines()]
        assert all(m["optimizer_stepped"] == 1 and m["grad_norm"] > 0 for m in lines)
        metrics[workers] = [(m["rewards"], m["planner_calls"], round(m["loss"], 6), round(m["grad_norm"], 6))
                            for m in lines]
    assert metrics[0] == metrics[2]
    start = TinyPlanner.load(init).model.state_dict()
    assert max(float((params[0][k] - start[k]).abs().max()) for k in start) > 1e-4  # the weights moved
    for k, v in params[0].items():
        torch.testing.assert_close(v, params[2][k], atol=1e-6, rtol=1e-5)


def test_oracle_through_ray_matches():
    seeds = list(range(20260601, 20260611))
    a = rollout("VideoUnmaskSwap", seeds, make_planner("oracle"), RolloutConfig())
    b = rollout("VideoUnmaskSwap", seeds, make_planner("oracle"), RolloutConfig(workers=2))
    assert [(r.success, r.steps) for r in a] == [(r.success, r.steps) for r in b]
    assert np.mean([r.success for r in a]) > 0.5
