"""RL pure functions against hand-computed numbers."""

import math

import pytest
import torch

from robosteer.rl import (clipped_pg_loss, grpo_advantages, kl_k3, ppo_bandit_advantages, rloo_advantages,
                          stage_advantages, token_entropy, value_loss, zero_variance)


def test_grpo_advantages_by_hand():
    r = torch.tensor([[1.0, 0.0, 0.5, 0.5], [0.2, 0.2, 0.2, 0.2]])
    a = grpo_advantages(r)
    assert torch.allclose(a, torch.tensor([[0.5, -0.5, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]))
    s = grpo_advantages(r, scale_std=True)
    std = math.sqrt((0.25 + 0.25) / 4)  # population std of [1, 0, .5, .5] = 0.35355
    assert torch.allclose(s[0], torch.tensor([0.5, -0.5, 0.0, 0.0]) / (std + 1e-6))
    assert torch.allclose(s[1], torch.zeros(4))


def test_rloo_advantages_by_hand():
    r = torch.tensor([[1.0, 0.0, 0.5]])
    # k=0: 1 - (0 + .5)/2 = .75; k=1: 0 - (1 + .5)/2 = -.75; k=2: .5 - (1 + 0)/2 = 0
    assert torch.allclose(rloo_advantages(r), torch.tensor([[0.75, -0.75, 0.0]]))
    assert torch.allclose(rloo_advantages(r), 3 / 2 * grpo_advantages(r))
    with pytest.raises(ValueError, match="K >= 2"):
        rloo_advantages(torch.tensor([[1.0]]))


def test_stage_advantages_by_hand():
    # one group of three: member 0 failed its first pick (stage 1), member 1 its second (stage 3), member 2
    # succeeded. Calls: (member, stage) = (0, 1), (1, 1), (1, 3), (2, 1), (2, 3).
    r = torch.tensor([[0.25, 0.75, 1.0]])
    reach = torch.tensor([[1.0, 3.0, float("inf")]])
    grp, mem, stg = torch.tensor([0] * 5), torch.tensor([0, 1, 1, 2, 2]), torch.tensor([1, 1, 3, 1, 3])
    a = stage_advantages(r, reach, grp, mem, stg)
    m1, m3 = 2.0 / 3.0, 0.875  # stage 1: everyone; stage 3: members 1 and 2
    assert torch.allclose(a, torch.tensor([0.25 - m1, 0.75 - m1, 0.75 - m3, 1.0 - m1, 1.0 - m3]))
    assert a[2] < 0 < a[1]  # the wrong second pick is not credited with the good first pick
    loo = stage_advantages(r, reach, grp, mem, stg, leave_one_out=True)
    assert torch.allclose(loo, torch.tensor([0.25 - 0.875, 0.75 - 0.625, 0.75 - 1.0, 1.0 - 0.5, 1.0 - 0.75]))
    # at the first stage (everyone present) it is GRPO / RLOO
    assert torch.allclose(a[[0, 1, 3]], grpo_advantages(r)[0])
    assert torch.allclose(loo[[0, 1, 3]], rloo_advantages(r)[0])
    # a member alone at its stage gets 0 with leave-one-out
    alone = stage_advantages(r, torch.tensor([[1.0, 1.0, 3.0]]), torch.tensor([0]), torch.tensor([2]),
                             torch.tensor([3]), leave_one_out=True)
    assert alone.tolist() == [0.0]


def test_ppo_bandit_advantage_detaches_the_value():
    v = torch.tensor([0.25, 0.5], requires_grad=True)
    a = ppo_bandit_advantages(torch.tensor([1.0, 0.0]), v)
    assert torch.allclose(a, torch.tensor([0.75, -0.5])) and not a.requires_grad
    assert torch.isclose(value_loss(v, torch.tensor([1.0, 0.0])), torch.tensor((0.75**2 + 0.5**2) / 2))


def test_zero_variance_groups():
    r = torch.tensor([[0.5, 0.5, 0.5], [0.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    assert zero_variance(r).tolist() == [True, False, True]


def test_clipped_loss_by_hand():
    # two sequences of two tokens; second sequence's last token is padding
    old = torch.log(torch.tensor([[0.5, 0.5], [0.5, 0.5]]))
    new = torch.log(torch.tensor([[0.8, 0.5], [0.3, 0.9]])).requires_grad_()
    mask = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    adv = torch.tensor([1.0, -1.0])
    loss, st = clipped_pg_loss(new, old, adv, mask, eps_low=0.2, eps_high=0.28)
    # ratios: 1.6 -> clipped to 1.28 (A>0), 1.0, 0.6 -> clipped to 0.8 (A<0: min(-0.6, -0.8) = -0.8)
    expected = -(1.28 * 1 + 1.0 * 1 + 0.8 * -1) / 3
    assert math.isclose(float(loss.detach()), expected, rel_tol=1e-6)
    assert math.isclose(st.clip_fraction, 2 / 3, rel_tol=1e-6) and st.tokens == 3
    loss.backward()
    # clipped tokens carry no gradient; the unclipped one has d(-r A)/d logp = -r A / 3 = -1/3
    assert torch.allclose(new.grad, torch.tensor([[0.0, -1 / 3], [0.0, 0.0]]), atol=1e-6)
    # Dr.GRPO constant normalization divides by the constant instead of the live-token count
    loss_c, _ = clipped_pg_loss(new, old, adv, mask, norm_tokens=10.0)
    assert math.isclose(float(loss_c.detach()), expected * 3 / 10, rel_tol=1e-6)


def test_asymmetric_clip_bounds():
    old = torch.zeros(1, 1)
    mask = torch.ones(1, 1)
    for r, adv, want in ((1.27, 1.0, 1.27), (1.29, 1.0, 1.28), (0.81, -1.0, -0.81), (0.79, -1.0, -0.8)):
        loss, _ = clipped_pg_loss(torch.log(torch.tensor([[r]])), old, torch.tensor([adv]), mask)
        assert math.isclose(-float(loss), want, rel_tol=1e-5), (r, adv)


def test_kl_k3_by_hand():
    logp = torch.log(torch.tensor([[0.5, 0.25]]))
    ref = torch.log(torch.tensor([[0.25, 0.25]]))
    d = math.log(0.25) - math.log(0.5)  # first token; second token d = 0 -> k3 = 0
    k3 = math.exp(d) - d - 1
    assert math.isclose(float(kl_k3(logp, ref, torch.ones(1, 2))), k3 / 2, rel_tol=1e-6)
    assert float(kl_k3(ref, ref, torch.ones(1, 2))) == 0.0


def test_token_entropy_by_hand():
    logits = torch.log(torch.tensor([[[0.5, 0.5], [1.0, 1e-12]]]))
    ent = token_entropy(logits, torch.tensor([[1.0, 0.0]]))  # only the uniform position counts
    assert math.isclose(float(ent), math.log(2), rel_tol=1e-6)


# ---------------------------------------------------------------------------- trainer


@pytest.fixture(scope="module")
def warm(tmp_path_factory):
    """A small random-weight planner with grammar-constrained decoding (always well-formed, so episodes run
    through both picks quickly)."""
    from robosteer.planners.tiny import TinyConfig, TinyPlanner

    d = tmp_path_factory.mktemp("rl") / "init"
    TinyPlanner(TinyConfig(d_model=32, n_layers=1, n_heads=2, constrained=True, max_new_tokens=40)).save(d)
    return d


def _cfg(warm, **kw):
    from robosteer.rl.config import RLConfig

    base = dict(init=f"ckpt:{warm}", task="ButtonUnmaskSwap", steps=2, group_size=2, groups_per_step=2,
                max_groups_drawn=3, eval_every=0, save_every=1, device="cpu", lr=1e-3)
    base.update(kw)
    return RLConfig(**base)


def _metrics(run):
    import json

    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


# A random planner on ButtonUnmaskSwap ends every episode at the same progress (every group has zero variance,
# GRPO keeps none); on easy PatternLock at temperature 1.5 it sometimes presses the first button of the
# pattern, so some groups have mixed rewards and GRPO / RLOO take optimizer steps.
MIXED = dict(task="PatternLock", difficulty="easy", temperature=1.5, group_size=4, max_groups_drawn=6)
DECODER = {"tok", "pos", "blocks", "ln_f", "head"}
MEMORY = {"encoder", "role", "slot", "recency", "cond", "temporal"}  # what --freeze memory freezes


def _moved(a, b):
    """Top-level modules of the planner whose weights differ between two state dicts."""
    return {k.split(".")[0] for k in a if not torch.equal(a[k], b[k])}


@pytest.mark.parametrize("algo", ["grpo", "rloo", "ppo"])
def test_rl_trainer_runs_and_logs(warm, tmp_path, algo):
    from robosteer.planners.base import load_planner
    from robosteer.rl.trainer import train_rl

    out = train_rl(_cfg(warm, algo=algo, **MIXED), tmp_path / algo)
    assert out["step"] == 2
    ms = _metrics(tmp_path / algo)
    assert [m["step"] for m in ms] == [1, 2]
    for m in ms:
        for key in ("reward_mean", "reward_std", "success", "zero_variance_frac", "optimizer_stepped", "grad_norm",
                    "kl", "entropy", "clip_frac", "invalid_rate", "coord_std_x", "time_env_s",
                    "time_generate_s", "time_learn_s", "cum_optimizer_steps"):
            assert key in m, key
        assert len(m["rewards"]) == m["groups_drawn"] * 4
        assert m["reward_mean"] == pytest.approx(sum(m["rewards"]) / len(m["rewards"]))
    steps = [m["optimizer_stepped"] for m in ms]
    assert steps == [1, 1] and ms[-1]["cum_optimizer_steps"] == 2, steps  # mixed groups: both steps learn
    assert all(m["grad_norm"] > 0 for m in ms)
    if algo == "ppo":
        assert ms[-1]["kl"] > 0.0  # PPO's KL to the warm start, after the first step moved the policy
    else:
        assert all(0 < m["groups_kept"] < m["groups_drawn"] for m in ms)  # DAPO dropped the equal-reward groups
    before = load_planner(str(warm)).model.state_dict()
    after = load_planner(str(tmp_path / algo / "last")).model.state_dict()
    assert _moved(before, after)


def test_stage_credit_and_frozen_memory_train_only_the_decoder(warm, tmp_path):
    from robosteer.planners.base import load_planner
    from robosteer.rl.trainer import train_rl

    train_rl(_cfg(warm, credit="stage", freeze="memory", steps=1, **MIXED), tmp_path / "st")
    train_rl(_cfg(warm, credit="episode", freeze="memory", steps=1, **MIXED), tmp_path / "ep")
    st, ep = _metrics(tmp_path / "st"), _metrics(tmp_path / "ep")
    assert st[0]["optimizer_stepped"] == ep[0]["optimizer_stepped"] == 1
    assert st[0]["rewards"] == ep[0]["rewards"]  # the same episodes ...
    before = load_planner(str(warm)).model.state_dict()
    after = load_planner(str(tmp_path / "st" / "last")).model.state_dict()
    moved = _moved(before, after)
    assert moved and moved <= DECODER and not moved & MEMORY, moved
    assert MEMORY & set(k.split(".")[0] for k in before)  # the frozen parts exist and stayed put
    # ... credited differently: a member alone at its second press gets advantage 0 there under stage credit
    by_episode = load_planner(str(tmp_path / "ep" / "last")).model.state_dict()
    assert _moved(after, by_episode)


def test_rl_resume_reproduces_the_uninterrupted_run(warm, tmp_path):
    from robosteer.planners.base import load_planner
    from robosteer.rl.trainer import train_rl

    cfg = _cfg(warm, algo="ppo", steps=2)
    train_rl(cfg, tmp_path / "full")
    train_rl(_cfg(warm, algo="ppo", steps=2), tmp_path / "cut", stop_after=1)
    train_rl(_cfg(warm, algo="ppo", steps=2), tmp_path / "cut", resume=True)
    a = load_planner(str(tmp_path / "full" / "last")).model.state_dict()
    b = load_planner(str(tmp_path / "cut" / "last")).model.state_dict()
    ma, mb = _metrics(tmp_path / "full"), _metrics(tmp_path / "cut")
    assert [m["optimizer_stepped"] for m in ma] == [1, 1]  # PPO's value baseline: every step learns
    assert _moved(load_planner(str(warm)).model.state_dict(), a)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [m["rewards"] for m in ma] == [m["rewards"] for m in mb]


def test_rl_config_errors(warm, tmp_path):
    from robosteer.errors import RobosteerError
    from robosteer.rl.trainer import train_rl

    with pytest.raises(RobosteerError, match="unknown algorithm 'gpro'.*grpo"):
        train_rl(_cfg(warm, algo="gpro"), tmp_path / "a")
    with pytest.raises(RobosteerError, match="group-size"):
        train_rl(_cfg(warm, group_size=1), tmp_path / "b")
    with pytest.raises(RobosteerError, match="unknown credit"):
        train_rl(_cfg(warm, credit="steps"), tmp_path / "f")
    with pytest.raises(RobosteerError, match="unknown --freeze"):
        train_rl(_cfg(warm, freeze="vision"), tmp_path / "g")
    with pytest.raises(RobosteerError, match="memory none"):
        train_rl(_cfg(warm, memory="none"), tmp_path / "c")
    with pytest.raises(RobosteerError, match="checkpoint not found"):
        train_rl(_cfg(warm, init="ckpt:/nonexistent"), tmp_path / "d")
    train_rl(_cfg(warm, steps=1), tmp_path / "e")
    with pytest.raises(RobosteerError, match="already holds a run"):
        train_rl(_cfg(warm, steps=1), tmp_path / "e")
    with pytest.raises(RobosteerError, match="differs.*lr"):
        train_rl(_cfg(warm, steps=2, lr=5e-4), tmp_path / "e", resume=True)


def test_batched_rollout_equals_sequential_with_per_episode_sample_seeds(warm):
    from robosteer.planners.base import load_planner
    from robosteer.rollout import RolloutConfig, rollout

    planner = load_planner(str(warm))
    cfg = RolloutConfig(sample=True, temperature=1.0)
    seeds, sample_seeds = [11, 11, 12, 13], [101, 102, 103, 104]
    rec_b: list = []
    batched = rollout("ButtonUnmaskSwap", seeds, planner, cfg, record=rec_b, sample_seeds=sample_seeds)
    for i, (s, ss) in enumerate(zip(seeds, sample_seeds)):
        rec_1: list = []
        alone = rollout("ButtonUnmaskSwap", [s], planner, cfg, record=rec_1, sample_seeds=[ss])[0]
        assert [c.token_ids for _, c in rec_1[0]] == [c.token_ids for _, c in rec_b[i]]
        assert (alone.progress, alone.success, alone.steps) == (batched[i].progress, batched[i].success,
                                                                batched[i].steps)
    # the two episodes of seed 11 share the layout but sample differently
    assert [c.token_ids for _, c in rec_b[0]] != [c.token_ids for _, c in rec_b[1]]


def test_sigkilled_run_resumes_to_the_uninterrupted_result(warm, tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    from robosteer.planners.base import load_planner

    args = ["train", "--algo", "grpo", "--init", f"ckpt:{warm}", "--task", "PatternLock", "--difficulty", "easy",
            "--temperature", "1.5", "--steps", "3", "--group-size", "4", "--groups", "2", "--max-groups-drawn", "6",
            "--save-every", "1", "--eval-every", "0", "--device", "cpu", "--lr", "1e-3"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    full, cut = tmp_path / "full", tmp_path / "cut"
    subprocess.run([sys.executable, "-m", "robosteer", *args, "--out", str(full)], check=True, env=env,
                   capture_output=True, timeout=600)
    proc = subprocess.Popen([sys.executable, "-m", "robosteer", *args, "--out", str(cut)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not (cut / "checkpoints" / "000001").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    resumed = subprocess.run([sys.executable, "-m", "robosteer", *args, "--out", str(cut), "--resume"], env=env,
                             capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    a = load_planner(str(full / "last")).model.state_dict()
    b = load_planner(str(cut / "last")).model.state_dict()
    ma = [json.loads(x) for x in (full / "metrics.jsonl").read_text().splitlines()]
    mb = [json.loads(x) for x in (cut / "metrics.jsonl").read_text().splitlines()]
    # the run learned after the kill point (a step after step 1 kept a mixed group), so equality means something
    assert sum(m["optimizer_stepped"] for m in ma[1:]) >= 1 and _moved(load_planner(str(warm)).model.state_dict(), a)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [m["step"] for m in mb] == [1, 2, 3]
    assert [m["rewards"] for m in ma] == [m["rewards"] for m in mb]


def test_invalid_outputs_never_get_a_positive_advantage():
    from robosteer.rl.trainer import _invalid_gets_the_worst

    adv = torch.tensor([0.5, 0.5, -0.25, 0.1])
    worst = torch.tensor([-0.25, -0.25, -0.25, 0.2])
    bad = torch.tensor([False, True, True, True])
    assert _invalid_gets_the_worst(adv, worst, bad).tolist() == [0.5, -0.25, -0.25, 0.0]


def test_gradient_cosines_are_bounded_and_reproducible(warm):
    from robosteer.planners.base import load_planner
    from robosteer.rl.diagnostics import gradient_cosines

    cfg = _cfg(warm, group_size=2, groups_per_step=1, max_groups_drawn=1, dynamic_sampling=False)
    out = gradient_cosines(load_planner(str(warm)), cfg, n=2, first_step=5)
    assert len(out["pairwise_cosine"]) == 1 and -1.0 <= out["pairwise_cosine"][0] <= 1.0
    again = gradient_cosines(load_planner(str(warm)), cfg, n=1, first_step=5)
    assert again["grad_norms"][0] == pytest.approx(out["grad_norms"][0], rel=1e-5)  # same step seed, same batch
    planner = load_planner(str(warm))
    by = out["by_module"]  # every trainable weight lands in exactly one module's slice
    assert sum(r["params"] for r in by.values()) == sum(p.numel() for p in planner.trainable_parameters())
    assert {"head", "tok", "encoder", "blocks.0.qkv"} <= set(by)
    assert all(-1.0 <= r["mean_cosine"] <= 1.0 for r in by.values())


def test_module_names_for_the_breakdown():
    from robosteer.rl.diagnostics import _module_of

    assert _module_of("blocks.2.xkv.weight") == "blocks.2.xkv"
    assert _module_of("blocks.0.mlp.0.bias") == "blocks.0.mlp"
    assert _module_of("tok.weight") == "tok"
    assert _module_of("base_model.model.model.layers.3.self_attn.q_proj.lora_A.default.weight") == "layers.3.self_attn"


def test_freeze_choices_match_the_tiny_planner():
    from robosteer.planners.tiny import TinyPlanner
    from robosteer.rl.config import FREEZE

    assert FREEZE == TinyPlanner.FREEZE_PARTS


def test_coarse_digit_mask_marks_the_first_digit_of_each_coordinate():
    from robosteer.planners.tokenizer import Tokenizer
    from robosteer.rl.diagnostics import coarse_digit_mask

    tok = Tokenizer()
    text = '{"current_subtask": "pick container at <412, 87>", "keyframe_positions": [3, 5]}'
    ids = tok.encode(text)
    marked = [tok.vocab[i] for i, m in zip(ids, coarse_digit_mask(ids)) if m]
    assert marked == ["4", "8"]  # the hundreds of y and the tens of x; keyframe digits are not coordinates
