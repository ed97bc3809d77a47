"""GRPO on steering modules of the frozen VLA: groups, dynamic sampling, the curriculum, BC warm start, exact
resume, and the `vla train` command."""

import json

import numpy as np
import pytest
import torch

from robosteer.envs.memtable.goal import GOAL_TASKS, TRAIN_STATES_START, is_eval_state
from robosteer.errors import RobosteerError
from robosteer.vla.config import VLATrainConfig


def _cfg(policy, **kw):
    base = dict(policy=str(policy), tasks="press_button", rollouts=8, per_state=4, steps=3, save_every=1,
                max_draws=2, lr=0.05, seed=3)
    return VLATrainConfig(**{**base, **kw})


def test_by_state_groups_share_one_state_and_batch_groups_draw_a_state_each():
    from robosteer.vla.trainer import draw_episodes

    pool = [(6, -1)]
    rng = np.random.default_rng(0)
    by_state = draw_episodes(VLATrainConfig(group_by="state", rollouts=8, per_state=4), pool, rng)
    assert len(by_state) == 8 and len({g for _, _, g in by_state}) == 2
    for g in (0, 1):
        assert len({s for _, s, gg in by_state if gg == g}) == 1
    batch = draw_episodes(VLATrainConfig(group_by="batch", rollouts=8), pool, rng)
    assert {g for _, _, g in batch} == {0} and len({s for _, s, _ in batch}) == 8
    assert all(s >= TRAIN_STATES_START for _, s, _ in by_state + batch)


def test_grpo_update_moves_the_module_towards_the_rewarded_episode(bc_policy):
    from robosteer.vla.modules import make_module
    from robosteer.vla.policy import VLAPolicy
    from robosteer.vla.trainer import Group, grpo_update

    pol = VLAPolicy.load(bc_policy)
    mod = make_module("soft_prompt", pol, k=4)
    frame = np.full((128, 128, 3), 120, np.uint8)
    instr = GOAL_TASKS[6].instruction
    b = pol.encode(frame[None].repeat(2, 0), [instr] * 2)
    good, bad = np.array([pol.actions.first_id + 10] * 3), np.array([pol.actions.first_id + 200] * 3)
    toks = torch.from_numpy(np.stack([good, bad]))
    before = pol.logprobs(b, toks, 1.3).sum(1).detach()
    g = Group([1.0, 0.0], [frame, frame], [instr] * 2, [good, bad], list(before[:, None].expand(2, 3).numpy() / 3),
              [0, 1], [TRAIN_STATES_START] * 2)
    g.logps = [pol.logprobs(b, toks, 1.3)[i].detach().numpy() for i in range(2)]
    opt = torch.optim.Adam(mod.parameters(), lr=0.05)
    m = grpo_update(pol, mod, opt, [g], VLATrainConfig())
    after = pol.logprobs(b, toks, 1.3).sum(1).detach()
    assert m["optimizer_stepped"] == 1 and m["grad_norm"] > 0 and m["policy_steps"] == 2
    # the rewarded episode's tokens gain, and gain on the unrewarded one's
    assert after[0] > before[0] and after[0] - after[1] > before[0] - before[1]
    assert grpo_update(pol, mod, opt, [], VLATrainConfig())["optimizer_stepped"] == 0
    mod.detach()


def test_resume_after_a_stop_equals_the_uninterrupted_run(bc_policy, tmp_path):
    from robosteer.vla.trainer import read_metrics, train_vla

    cfg = _cfg(bc_policy, group_by="state", seed=1)  # a seed whose later steps keep mixed groups
    full = train_vla(cfg, tmp_path / "a")
    train_vla(cfg, tmp_path / "b", stop_after=1)
    part = train_vla(cfg, tmp_path / "b", resume=True)
    assert full["step"] == part["step"] == 3
    ma, mb = read_metrics(tmp_path / "a"), read_metrics(tmp_path / "b")
    keep = lambda rows: [{k: v for k, v in r.items() if not k.startswith("time_")} for r in rows]  # noqa: E731
    assert keep(ma) == keep(mb)
    assert any(r.get("optimizer_stepped") for r in ma), "no step kept a group with mixed rewards"
    from safetensors.torch import load_file

    wa = load_file(str(tmp_path / "a" / "last" / "module.safetensors"))
    wb = load_file(str(tmp_path / "b" / "last" / "module.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert any(wa[k].abs().sum() > 0 for k in wa)  # the soft prompt moved from zero


def test_dynamic_sampling_keeps_only_groups_with_mixed_rewards(bc_policy, tmp_path):
    from robosteer.vla.policy import VLAPolicy
    from robosteer.vla.trainer import collect, train_pool

    pol = VLAPolicy.load(bc_policy)
    # at temperature 1.5 the cloned policy succeeds on a few training states in some trials: mixed groups
    cfg = _cfg(bc_policy, group_by="state", max_draws=3, temperature=1.5)
    groups, info = collect(pol, cfg, 0, train_pool(cfg), {})
    assert groups, "no draw had a group with mixed rewards"
    assert all(0 < np.mean(g.rewards) < 1 for g in groups)
    assert all(len(set(g.states)) == 1 and not is_eval_state(g.states[0]) for g in groups)
    assert 1 <= info["groups_kept"] == len(groups) <= 2 and info["episodes_drawn"] % 8 == 0
    assert info["episodes_kept"] == 4 * len(groups) < info["episodes_drawn"]  # equal-reward groups dropped
    off, info_off = collect(pol, _cfg(bc_policy, group_by="state", dynamic_sampling=False), 0, train_pool(cfg), {})
    assert len(off) == 2 and info_off["draws"] == 1


def test_curriculum_reads_training_states_and_refuses_evaluation_ones(tmp_path):
    from robosteer.vla.trainer import train_pool

    rows = [{"state": TRAIN_STATES_START + i, "rate": r} for i, r in enumerate([0.9, 0.5, 0.6, 0.0])]
    (tmp_path / "train.json").write_text(json.dumps({"task": "press_button", "states": rows}))
    pool = train_pool(VLATrainConfig(tasks="press_button", curriculum=str(tmp_path / "train.json")))
    assert pool == [(6, TRAIN_STATES_START), (6, TRAIN_STATES_START + 2)]
    (tmp_path / "eval.json").write_text(json.dumps({"task": "press_button", "states": [{"state": 3, "rate": 1.0}]}))
    with pytest.raises(RobosteerError, match="evaluation states"):
        train_pool(VLATrainConfig(tasks="press_button", curriculum=str(tmp_path / "eval.json")))
    with pytest.raises(RobosteerError, match="not found"):
        train_pool(VLATrainConfig(curriculum=str(tmp_path / "none.json")))
    with pytest.raises(RobosteerError, match="lower --curriculum-min"):
        train_pool(VLATrainConfig(tasks="press_button", curriculum=str(tmp_path / "train.json"), curriculum_min=0.95))


def test_bc_warm_start_lowers_the_modules_demonstration_loss(bc_policy, tmp_path):
    from robosteer.vla.bc import collect_demos
    from robosteer.vla.modules import make_module
    from robosteer.vla.policy import VLAPolicy
    from robosteer.vla.trainer import _suite, bc_warm_start, read_metrics, train_vla

    train_vla(_cfg(bc_policy, module="prefix", k=4, steps=1, bc_steps=3, bc_demos=2), tmp_path / "w")
    head = read_metrics(tmp_path / "w")[0]
    assert head["parameters"] == 1 * 2 * 2 * 4 * 16 + 1  # K, V and the gate
    # the loss on every demonstration row, before and after the warm start (not one minibatch against others)
    pol = VLAPolicy.load(bc_policy)
    cfg = _cfg(bc_policy, module="prefix", k=4, bc_steps=100, bc_demos=2)
    suite = _suite(cfg)
    demos = collect_demos(2, suite.parse_tasks("press_button"), suite=suite)
    tokens = torch.from_numpy(pol.action_tokens(demos.actions))

    def nll():
        with torch.no_grad():
            batch = pol.encode(demos.frames, [suite.instructions[t] for t in demos.task])
            return float(-pol.logprobs(batch, tokens).mean())

    frozen = nll()
    mod = make_module("prefix", pol, k=4)
    assert nll() == frozen  # the gated prefix is transparent at initialisation
    bc_warm_start(pol, mod, cfg)
    assert nll() < 0.95 * frozen  # 0.348 -> 0.306 nats a token here
    mod.detach()


def test_bad_train_configs_are_one_line_errors(bc_policy, tmp_path):
    from robosteer.vla.trainer import train_vla

    with pytest.raises(RobosteerError, match="unknown steering module 'prompt'"):
        VLATrainConfig(module="prompt").check()
    with pytest.raises(RobosteerError, match="per_state >= 2 dividing rollouts"):
        VLATrainConfig(group_by="state", rollouts=6, per_state=4).check()
    with pytest.raises(RobosteerError, match="unknown --group-by"):
        VLATrainConfig(group_by="task").check()
    with pytest.raises(RobosteerError, match="--policy is required"):
        train_vla(VLATrainConfig(), tmp_path / "x")
    train_vla(_cfg(bc_policy, steps=1), tmp_path / "r")
    with pytest.raises(RobosteerError, match="config differs"):
        train_vla(_cfg(bc_policy, steps=1, lr=0.5), tmp_path / "r", resume=True)


def test_vla_train_command_and_train_split_states(bc_policy, tmp_path):
    import subprocess
    import sys

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "robosteer", "vla", *args], capture_output=True, text=True)

    r = cli("states", "--policy", str(bc_policy), "--task", "press_button", "--split", "train", "--states", "3",
            "--trials", "2", "--out", str(tmp_path / "st"))
    assert r.returncode == 0, r.stderr
    diag = json.loads((tmp_path / "st" / "states.json").read_text())
    assert all(s["state"] >= TRAIN_STATES_START for s in diag["states"])
    r = cli("train", "--policy", str(bc_policy), "--out", str(tmp_path / "t"), "--tasks", "press_button",
            "--module", "prefix", "-k", "2", "--steps", "1", "--rollouts", "4", "--curriculum",
            str(tmp_path / "st" / "states.json"), "--curriculum-min", "0")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "t" / "last" / "module.json").is_file()
    r = cli("train", "--out", str(tmp_path / "u"))
    assert r.returncode == 2 and "--policy is required" in r.stderr
    r = cli("train", "--policy", str(bc_policy), "--out", str(tmp_path / "v"), "--act-loop", "fast")
    assert r.returncode == 2 and "unknown --act-loop 'fast'" in r.stderr and not (tmp_path / "v").exists()
    if not torch.cuda.is_available():  # the device option reaches the trainer: no CUDA here, one line, nothing written
        r = cli("train", "--policy", str(bc_policy), "--out", str(tmp_path / "w"), "--device", "cuda")
        assert r.returncode == 2 and "no CUDA device" in r.stderr and not (tmp_path / "w").exists()


def _remote(policy_dir, folder):
    import shutil

    from vla_remote import make_remote

    shutil.copytree(policy_dir, folder)
    return make_remote(folder)


def test_grpo_on_a_remote_code_checkpoint_never_prompts_and_resumes(bc_policy, tmp_path):
    import subprocess
    import sys
    import time

    from safetensors.torch import load_file

    from robosteer.vla.trainer import read_metrics, train_vla

    remote = _remote(bc_policy, tmp_path / "remote")

    def cli(*args):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "robosteer", "vla", *args], capture_output=True, text=True,
                           stdin=subprocess.DEVNULL, timeout=300)
        return r, time.perf_counter() - t0

    base = ["--policy", str(remote), "--tasks", "press_button", "--rollouts", "4", "--per-state", "2",
            "--steps", "1", "--module", "prefix", "--k", "2"]
    r, _ = cli("train", *base, "--out", str(tmp_path / "no-flag"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--trust-remote-code" in r.stderr
    assert not (tmp_path / "no-flag").exists()
    r, wall = cli("train", *base, "--trust-remote-code", "--out", str(tmp_path / "cli"))
    assert r.returncode == 0, r.stderr
    assert "[y/N]" not in r.stdout + r.stderr and wall < 120  # no question asked (and none timed out)
    assert (tmp_path / "cli" / "last" / "module.safetensors").exists()
    r, _ = cli("eval", "--policy", str(remote), "--tasks", "press_button", "--states", "0-1")
    assert r.returncode == 2 and "--trust-remote-code" in r.stderr and len(r.stderr.strip().splitlines()) == 1

    cfg = dict(policy=str(remote), trust_remote_code=True, tasks="press_button", rollouts=8, per_state=4, steps=3,
               save_every=1, max_draws=2, lr=0.05, seed=6, group_by="state", module="prefix", k=2)
    train_vla(VLATrainConfig(**cfg), tmp_path / "a")
    train_vla(VLATrainConfig(**cfg), tmp_path / "b", stop_after=1)
    train_vla(VLATrainConfig(**cfg), tmp_path / "b", resume=True)
    ma, mb = read_metrics(tmp_path / "a"), read_metrics(tmp_path / "b")
    assert any(m.get("optimizer_stepped") for m in ma[1:]), "no step after the cut learned"
    wa = load_file(str(tmp_path / "a" / "last" / "module.safetensors"))
    wb = load_file(str(tmp_path / "b" / "last" / "module.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    keep = lambda rows: [{k: v for k, v in r.items() if not k.startswith("time_")} for r in rows]  # noqa: E731
    assert keep(ma) == keep(mb)
