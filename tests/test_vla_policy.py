"""MemTable-Goal, the embedded token-action VLA, its episodes, behaviour cloning and evaluation."""

import json

import numpy as np
import pytest
from checks import icc1_by_hand
import torch

from robosteer.envs.memtable.goal import (GOAL_TASKS, N_EVAL_STATES, TRAIN_STATES_START, GoalEnv, GoalExpert,
                                          check_state, goal_spec, state_seed, task_id)
from robosteer.envs.registry import SPLITS
from robosteer.errors import RobosteerError
from robosteer.vla.action_tokenizer import ActionStats
from robosteer.vla.rollout import run_expert, run_policy

STATS = ActionStats([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0], [True, True, False])


# ---------------------------------------------------------------------------------------------- the goal suite
def test_goal_suite_has_ten_memory_free_tasks_in_one_scene():
    assert len(GOAL_TASKS) == 10 and len({t.instruction for t in GOAL_TASKS}) == 10
    a, b = goal_spec(0, 3), goal_spec(5, 3)
    assert [o.kind for o in a.objects] == [o.kind for o in b.objects]  # one scene, the instruction differs


def test_evaluation_and_training_states_come_from_disjoint_seed_ranges():
    ev = {state_seed(t, s) for t in range(10) for s in range(N_EVAL_STATES)}
    tr = {state_seed(t, s) for t in range(10) for s in range(TRAIN_STATES_START, TRAIN_STATES_START + 2000)}
    assert not ev & tr and len(ev) == 500 and len(tr) == 20_000
    assert all(SPLITS["test"][0] <= s < SPLITS["test"][1] for s in ev)
    assert all(SPLITS["train"][0] <= s < SPLITS["train"][1] for s in tr)


def test_scripted_expert_solves_every_task_on_held_out_states():
    for t in range(10):
        env = GoalEnv([t] * 20, list(range(20)))
        ep = run_expert(env, GoalExpert(env), record=False)
        assert ep.success.mean() >= 0.8, (GOAL_TASKS[t].name, ep.success.mean())


def test_an_episode_is_identical_alone_and_inside_a_batch():
    states = [TRAIN_STATES_START + i for i in range(6)]
    env = GoalEnv([i % 10 for i in range(6)], states, noise_seeds=[7, 8, 9, 10, 11, 12])
    ep = run_expert(env, GoalExpert(env))
    alone = GoalEnv([3], [states[3]], noise_seeds=[10])
    ep1 = run_expert(alone, GoalExpert(alone))
    mine = [k for k, e in enumerate(ep.row_episode) if e == 3]
    assert ep1.success[0] == ep.success[3] and ep1.steps[0] == ep.steps[3]
    np.testing.assert_array_equal(np.stack(ep1.actions), np.stack([ep.actions[k] for k in mine]))
    np.testing.assert_array_equal(np.stack(ep1.frames), np.stack([ep.frames[k] for k in mine]))


def test_frames_are_rendered_only_for_the_episodes_asked_for():
    env = GoalEnv([0, 1, 2], [0, 1, 2])
    assert env.observe([1]).shape == (1, 128, 128, 3)
    assert env.observe().shape == (3, 128, 128, 3)


def test_bad_task_state_and_action_shape_are_one_line_errors():
    with pytest.raises(RobosteerError, match="tasks are 0..9"):
        task_id(10)
    with pytest.raises(RobosteerError, match="did you mean"):
        task_id("red_in_bim")
    with pytest.raises(RobosteerError, match="evaluation states are 0..49"):
        check_state(50)
    env = GoalEnv([0], [0])
    with pytest.raises(RobosteerError, match=r"actions \[N=1, 3\]"):
        env.step(np.zeros((2, 3)))


# ---------------------------------------------------------------------------------------------- the policy
@pytest.fixture(scope="module")
def policy():
    from robosteer.vla.policy import TinyVLASpec, VLAPolicy, build_tiny_vla

    model, tok = build_tiny_vla([t.instruction for t in GOAL_TASKS], TinyVLASpec(hidden=32, layers=2, heads=4))
    return VLAPolicy(model, tok, STATS)


def test_prompt_is_openvlas_and_action_tokens_are_the_last_256_ids(policy):
    from robosteer.vla.policy import prompt_text

    assert prompt_text("Put the red cube in the bin.") == \
        "In: What action should the robot take to put the red cube in the bin?\nOut:"
    ids = policy.prompt_ids(GOAL_TASKS[1].instruction)
    assert ids[0] == policy.bos_id and policy.tokenizer.unk_token_id not in ids
    vocab = len(policy.tokenizer)
    assert policy.actions.first_id == vocab - 256
    assert policy.tokenizer.convert_ids_to_tokens(vocab - 1) == "<a255>"


def test_sampled_logprobs_equal_teacher_forced_ones(policy):
    env = GoalEnv(list(range(10)), list(range(10)))
    b = policy.encode(env.observe(), env.instructions)
    _, toks, lp = policy.act(b, True, 1.3, list(range(10)), [3] * 10)
    tf = policy.logprobs(b, torch.from_numpy(toks), temperature=1.3)
    np.testing.assert_allclose(lp, tf.double().numpy(), atol=1e-4)
    assert policy.actions.is_action(toks).all()


def test_batched_acting_equals_one_episode_at_a_time(policy):
    env = GoalEnv(list(range(10)), list(range(10)))
    frames = env.observe()
    b = policy.encode(frames, env.instructions)
    steps = [7 * i for i in range(10)]
    _, toks, lp = policy.act(b, True, 1.0, list(range(10)), steps)
    for i in (0, 4, 9):
        bi = policy.encode(frames[i:i + 1], env.instructions[i:i + 1])
        _, ti, li = policy.act(bi, True, 1.0, [i], [steps[i]])
        np.testing.assert_array_equal(ti[0], toks[i])
        np.testing.assert_allclose(li[0], lp[i], atol=1e-5)
    _, later, _ = policy.act(b, True, 1.0, list(range(10)), [s + 1 for s in steps])
    assert not np.array_equal(later, toks)  # the control step is part of the noise's index


def test_policy_round_trips_through_its_folder(policy, tmp_path):
    from robosteer.vla.policy import VLAPolicy

    policy.save(tmp_path / "p")
    assert {"config.json", "model.safetensors", "action_stats.json", "tokenizer.json"} <= \
        {p.name for p in (tmp_path / "p").iterdir()}
    back = VLAPolicy.load(tmp_path / "p")
    env = GoalEnv([2, 3], [0, 1])
    b = policy.encode(env.observe(), env.instructions)
    a1, t1, _ = policy.act(b, False)
    a2, t2, _ = back.act(back.encode(env.observe(), env.instructions), False)
    np.testing.assert_array_equal(t1, t2)
    (tmp_path / "p" / "action_stats.json").unlink()
    with pytest.raises(RobosteerError, match="action statistics"):
        VLAPolicy.load(tmp_path / "p")


def test_decoded_actions_are_simulator_commands(policy):
    toks = policy.action_tokens(np.array([[1.0, -1.0, 1.0], [0.0, 0.5, -1.0]]))
    a = policy.decode(toks)
    np.testing.assert_allclose(a[:, :2], [[1.0, -1.0], [0.0, 0.5]], atol=1 / 255 + 1e-9)
    np.testing.assert_array_equal(a[:, 2], [1.0, -1.0])


def test_policy_episodes_are_reproducible_by_seed(policy):
    def run(states, seeds):
        env = GoalEnv([1] * len(states), states, noise_seeds=seeds)
        return run_policy(env, policy, seeds, record=True)

    a = run([0, 1, 2], [5, 6, 7])
    b = run([1], [6])
    assert a.steps[1] == b.steps[0]
    mine = [k for k, e in enumerate(a.row_episode) if e == 1]
    np.testing.assert_array_equal(np.stack(b.tokens), np.stack([a.tokens[k] for k in mine]))


def _act_both_ways(policy, kinds=()):
    """(cache, graph) results of one sampled and one greedy act over a mixed batch (rows padded between BOS and
    the text) with the modules ``kinds`` attached, trained away from their initialisation."""
    from robosteer.vla.modules import make_module
    from robosteer.vla.policy import VLAPolicy

    graph = VLAPolicy(policy.model, policy.tokenizer, STATS, act_loop="graph")
    assert policy.act_loop == "cache" and graph.act_loop == "graph"  # auto on the CPU: cache
    mods = [make_module(k, policy, k=48 if k == "soft_prompt" else 4) for k in kinds]
    try:
        with torch.no_grad():
            for m in mods:
                for p in m.parameters():
                    p.normal_(0, 0.5)
        env = GoalEnv([6, 0, 1, 3, 9], [0, 1, 2, 3, 4])
        b = policy.encode(env.observe(), env.instructions)
        out = []
        for pol in (policy, graph):
            sampled = pol.act(b, True, 1.3, [0, 1, 2, 3, 4], [5, 0, 2, 9, 1])
            greedy = pol.act(b, False)
            out.append((sampled, greedy))
        return out, graph
    finally:
        for m in mods:
            m.detach()


@pytest.mark.parametrize("kinds", [(), ("soft_prompt",), ("prefix",)])
def test_the_graph_decode_loop_acts_as_transformers_cache_does(policy, kinds):
    """act_loop=graph (the planners' static-buffer decode loop, run eagerly here as a GPU replays it) against
    transformers' growing cache: the same tokens and log-probs, sampled and greedy, with a module attached."""
    (cache, graph), pol = _act_both_ways(policy, kinds)
    for a, g in zip(cache, graph):
        np.testing.assert_array_equal(a[1], g[1])
        np.testing.assert_allclose(a[2], g[2], atol=1e-5)
        np.testing.assert_array_equal(a[0], g[0])
    assert pol._loop is not None and pol._loop.allocations >= 1  # the decode loop ran


def test_the_graph_decode_loop_reuses_its_buffers_as_a_rollout_shrinks(policy):
    from robosteer.vla.policy import VLAPolicy

    graph = VLAPolicy(policy.model, policy.tokenizer, STATS, act_loop="graph")
    env = GoalEnv(list(range(10)), list(range(10)))
    frames = env.observe()
    for n in (10, 9, 12, 16):  # one bucket of 16 rows
        b = graph.encode(np.concatenate([frames, frames])[:n], (env.instructions * 2)[:n])
        graph.act(b, True, 1.0, list(range(n)))
    assert graph._loop.allocations == 1
    with pytest.raises(RobosteerError, match="unknown act loop"):
        VLAPolicy(policy.model, policy.tokenizer, STATS, act_loop="fast")


# ---------------------------------------------------------------------------------------------- steering modules
def test_soft_prompt_is_bit_identical_at_init_and_prefix_transparent_on_the_vla(policy):
    from robosteer.vla.modules import make_module

    env = GoalEnv(list(range(4)), list(range(4)))
    b = policy.encode(env.observe(), env.instructions)
    toks = torch.from_numpy(policy.act(b, False)[1])
    base = policy.logprobs(b, toks)
    for kind in ("soft_prompt", "prefix"):
        mod = make_module(kind, policy, k=4)
        try:
            lp = policy.logprobs(b, toks)
            if kind == "soft_prompt":
                assert torch.equal(lp, base)
            else:
                assert (lp - base).abs().max() < 1e-6
            lp.sum().backward()
            assert all(p.grad is not None for p in mod.parameters() if p.requires_grad)
            assert all(p.grad is None for p in policy.model.parameters())
        finally:
            mod.detach()


def test_soft_prompt_skips_the_padding_between_bos_and_text(policy):
    from robosteer.vla.soft_prompt import SoftPromptModule

    dim = policy.model.get_input_embeddings().embedding_dim
    sp = SoftPromptModule(3, dim).attach(policy.model, policy.bos_id, policy.pad_id)
    try:
        with torch.no_grad():
            sp.phi.normal_()
        short, long_ = GOAL_TASKS[6].instruction, GOAL_TASKS[0].instruction  # padded and unpadded rows
        frames = GoalEnv([6, 0], [0, 0]).observe()
        both = policy.encode(frames, [short, long_])
        alone = policy.encode(frames[:1], [short])
        toks = torch.full((2, 3), policy.actions.first_id + 100)
        np.testing.assert_allclose(policy.logprobs(both, toks)[0].detach().numpy(),
                                   policy.logprobs(alone, toks[:1])[0].detach().numpy(), atol=1e-5)
    finally:
        sp.detach()


@pytest.mark.parametrize("kind", ["soft_prompt", "prefix"])
def test_sampled_logps_equal_teacher_forced_ones_with_a_trained_module(policy, kind):
    """What GRPO's ratio needs: with a module attached (a soft prompt longer than the prompt, so it must not
    spill onto the action tokens teacher forcing appends), the log-probs recorded while sampling with the KV
    cache equal those recomputed in one teacher-forced pass."""
    from robosteer.vla.modules import make_module
    

    mod = make_module(kind, policy, k=48)
    try:
        with torch.no_grad():
            for p in mod.parameters():
                p.normal_(0, 0.5)
        frames = GoalEnv([6, 0, 1], [0, 1, 2]).observe()
        b = policy.encode(frames, [GOAL_TASKS[t].instruction for t in (6, 0, 1)])
        _, toks, lps = policy.act(b, True, 1.3, [0, 1, 2])
        tf = policy.logprobs(b, torch.from_numpy(toks), 1.3).detach().double().numpy()
        np.testing.assert_allclose(tf, lps, atol=1e-4)
    finally:
        mod.detach()


def test_module_checkpoint_round_trip_and_wrong_size_error(policy, tmp_path):
    from robosteer.vla.modules import load_module, make_module, save_module
    from robosteer.vla.policy import TinyVLASpec, VLAPolicy, build_tiny_vla

    mod = make_module("prefix", policy, k=4)
    with torch.no_grad():
        mod.v.normal_()
    save_module(mod, tmp_path / "m")
    mod.detach()
    back = load_module(tmp_path / "m", policy)
    assert torch.equal(back.v, mod.v)
    back.detach()
    other, tok = build_tiny_vla([t.instruction for t in GOAL_TASKS], TinyVLASpec(hidden=16, layers=1, heads=2))
    with pytest.raises(RobosteerError, match="another model size"):
        load_module(tmp_path / "m", VLAPolicy(other, tok, STATS))


# ---------------------------------------------------------------------------------------------- BC and evaluation
def test_bc_writes_a_loadable_policy_with_its_table(tmp_path):
    from robosteer.vla.bc import train_bc
    from robosteer.vla.config import BCConfig
    from robosteer.vla.policy import VLAPolicy

    cfg = BCConfig(demos_per_task=2, steps=3, batch=8, hidden=16, layers=1, heads=2, eval_trials=0)
    info = train_bc(cfg, tmp_path / "bc", progress=False)
    assert info["demos"] >= 15 and np.isfinite(info["final_loss"])
    nll = info["heldout_nll_per_dim"]
    assert len(nll) == 3 and nll == json.loads((tmp_path / "bc" / "bc_config.json").read_text())["heldout_nll_per_dim"]
    pol = VLAPolicy.load(tmp_path / "bc")
    stats = json.loads((tmp_path / "bc" / "action_stats.json").read_text())
    assert stats["mask"] == [True, True, False]
    assert pol.action_dim == 3
    with pytest.raises(RobosteerError, match="already holds a policy"):
        train_bc(cfg, tmp_path / "bc", progress=False)


@pytest.mark.slow
def test_bc_drives_the_held_out_nll_well_below_uniform(bc_policy):
    """The shared fixture: 16 press_button demonstrations, 300 steps. Held-out demonstrations come from
    training states the cloning data never used; uniform logits over the 256 bins give log 256 = 5.55 nats."""
    import math

    nll = json.loads((bc_policy / "bc_config.json").read_text())["heldout_nll_per_dim"]
    uniform = math.log(256)
    assert sum(nll) / 3 < 0.5 * uniform and max(nll) < 0.8 * uniform, nll  # 2.87, 4.14, 0.08 here
    assert nll[2] < 0.05 * uniform  # the gripper's bin is read from the image and the instruction


def test_evaluation_pairs_with_robosteer_compare(policy, tmp_path):
    from robosteer.eval.compare import compare_files
    from robosteer.vla.evaluate import evaluate_policy, task_table, write_eval

    res = evaluate_policy(policy, [1, 6], [0, 1, 2], trials=2)
    assert res["episodes"] == 12 and {r["task"] for r in res["tasks"]} == {"red_in_bin", "press_button"}
    assert set(res["tasks"][0]["outcomes"]) == {f"{s}/{k}" for s in range(3) for k in range(2)}
    again = evaluate_policy(policy, [1, 6], [0, 1, 2], trials=2)
    assert again["tasks"] == res["tasks"]  # every (state, trial) is seeded
    write_eval(res, tmp_path / "a.json")
    write_eval(again, tmp_path / "b.json")
    r = compare_files(tmp_path / "a.json", tmp_path / "b.json")
    assert r["n"] == 12 and r["only_a"] == r["only_b"] == 0
    assert "| **overall** |" in task_table(res)


def test_state_diagnostic_writes_json_and_plot(policy, tmp_path):
    from robosteer.vla.states import write_state_diagnostic

    res = write_state_diagnostic(policy, 6, [0, 1, 2, 3], 3, 8, 1.0, tmp_path)
    assert len(res["states"]) == 4 and res["episodes"] == 12
    assert (tmp_path / "states.png").stat().st_size > 1000
    rows = res["states"]  # ICC(1) by hand from the per-state counts (binary trials)
    assert sum(r["trials"] for r in rows) == 12 and all(r["trials"] == 3 for r in rows)
    trials = [[1.0] * r["successes"] + [0.0] * (r["trials"] - r["successes"]) for r in rows]
    if len({r["successes"] for r in rows}) > 1 or 0 < rows[0]["successes"] < 3:
        assert res["variance"]["icc"] == pytest.approx(icc1_by_hand(trials), abs=1e-9)
    else:  # every trial alike: no variance to split, reported as 0
        assert res["variance"]["icc"] == 0.0


# ---------------------------------------------------------------------------------------------- remote code
def test_a_checkpoint_with_its_own_modeling_code_needs_trust_remote_code(policy, tmp_path):
    from robosteer.vla.policy import VLAPolicy

    from vla_remote import make_remote

    folder = tmp_path / "remote"
    policy.save(folder)
    make_remote(folder)
    with pytest.raises(RobosteerError, match="--trust-remote-code"):
        VLAPolicy.load(folder)
    remote = VLAPolicy.load(folder, trust_remote_code=True)
    assert type(remote.model).__name__ == "RemoteVLAForActionPrediction"
    assert remote.model.config._attn_implementation == "sdpa"
    env = GoalEnv([1, 2], [0, 0])
    b = policy.encode(env.observe(), env.instructions)
    np.testing.assert_array_equal(policy.act(b, False)[1], remote.act(b, False)[1])
    from robosteer.vla.modules import make_module

    mod = make_module("prefix", remote, k=2)  # the prefix reaches the remote model's SDPA
    assert mod.k.abs().sum() > 0
    mod.detach()


def test_vla_commands_end_to_end_and_bad_input_is_one_line(tmp_path):
    import subprocess
    import sys

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "robosteer", "vla", *args], capture_output=True, text=True)

    r = cli("tiny", "--out", str(tmp_path / "p"), "--hidden", "16", "--layers", "1")
    assert r.returncode == 0, r.stderr
    r = cli("eval", "--policy", str(tmp_path / "p"), "--tasks", "press_button", "--states", "0-1",
            "--json", str(tmp_path / "e.json"))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "e.json").read_text())["episodes"] == 2
    r = cli("eval", "--policy", str(tmp_path / "missing"))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "vla bc" in r.stderr
    r = cli("eval", "--policy", str(tmp_path / "p"), "--states", "0-60")
    assert r.returncode == 2 and "evaluation states are 0..49" in r.stderr
    assert not (tmp_path / "missing").exists()


def test_vla_without_transformers_is_one_line(monkeypatch):
    import importlib.util

    from robosteer.vla.policy import require_transformers

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "transformers" else real(name, *a))
    with pytest.raises(RobosteerError, match=r"pip install -e '\.\[vla\]'"):
        require_transformers()


def test_run_policy_reports_where_the_time_went(policy):
    env = GoalEnv([6, 1], [0, 1])
    spent = {}
    ep = run_policy(env, policy, [1, 2], timings=spent, video_of=(1,))
    assert set(spent) == {"render", "encode", "policy", "env"} and all(v > 0 for v in spent.values())
    assert len(ep.videos[1]) == ep.steps[1] and 0 not in ep.videos


def test_random_shift_moves_the_scene_points_with_the_image():
    from robosteer.vla.bc import random_shift

    size = 16
    img = torch.zeros(5, 3, size, size)
    img[:, :, 6, 9] = 1.0  # one bright pixel at row 6, column 9
    lin = torch.linspace(-1.0, 1.0, size)
    pts = torch.tensor([[[lin[6], lin[9]]]]).repeat(5, 1, 1)
    out, moved = random_shift(img, 3, np.random.default_rng(0), pts)
    for i in range(5):
        r, c = divmod(int(out[i, 0].argmax()), size)
        assert torch.allclose(moved[i, 0], torch.stack([lin[r], lin[c]]), atol=1e-5)
    same, kept = random_shift(img, 0, np.random.default_rng(0), pts)
    assert same is img and kept is pts


def test_scene_points_are_the_objects_and_gripper_in_frame_coordinates():
    env = GoalEnv([1, 3], [0, 1])
    pts = env.scene([0, 1])
    assert pts.shape == (2, 7, 2) and pts.dtype == np.float32 and np.abs(pts).max() <= 1.0
    np.testing.assert_allclose((pts[:, 6] + 1) / 2 * 255, env.world.gpos, atol=1e-3)


def test_action_ids_follow_a_padded_checkpoints_own_vocabulary(policy, tmp_path):
    """A checkpoint padded the OpenVLA way (64 embedding rows past its real tokens, ``text_config.vocab_size``
    counting them, ``pad_to_multiple_of`` 64): its action ids are ``vocab_size - pad_to_multiple_of - 256 ..``,
    the same tokens as the unpadded model's, never the padding rows."""
    import copy

    from robosteer.vla.policy import VLAPolicy, action_vocab_size

    n = policy.model.get_input_embeddings().num_embeddings
    model = copy.deepcopy(policy.model)
    model.language_model.resize_token_embeddings(n + 64, mean_resizing=False)
    model.config.text_config = {**model.config.text_config, "vocab_size": n + 64}
    model.config.pad_to_multiple_of = 64
    VLAPolicy(model, policy.tokenizer, policy.stats).save(tmp_path / "padded")
    padded = VLAPolicy.load(tmp_path / "padded")
    assert padded.model.get_input_embeddings().num_embeddings == n + 64
    # OpenVLA: vocab_size = text_config.vocab_size - pad_to_multiple_of; action ids vocab_size - 256 .. vocab_size - 1
    assert padded.actions.vocab_size == (n + 64) - 64 == n
    assert padded.actions.first_id == policy.actions.first_id == n - 256
    assert not padded.actions.first_id <= padded.pad_id < padded.actions.vocab_size
    env = GoalEnv([1, 2, 3], [0, 0, 1])
    b = padded.encode(env.observe(), env.instructions)
    np.testing.assert_array_equal(padded.act(b, False)[1], policy.act(b, False)[1])
    tokens = padded.action_tokens(np.array([[-1.0, 0.0, 1.0]]))
    assert tokens.max() < n and tokens.min() >= n - 256  # the extreme values map inside the real vocabulary
    assert padded.decode(tokens)[0, 0] == pytest.approx(policy.decode(tokens)[0, 0])

    class Cfg:
        text_config = {"vocab_size": 32064}
        pad_to_multiple_of = 64

    class Tok:
        vocab_size = 32000

    assert action_vocab_size(Cfg(), Tok(), 32064) == 32000  # OpenVLA-7B: action ids 31,744..31,999
    with pytest.raises(RobosteerError, match="no room for 256"):
        action_vocab_size(object(), type("T", (), {"vocab_size": 200})(), 200)
    with pytest.raises(RobosteerError, match="embeds only"):
        action_vocab_size(object(), Tok(), 1000)


def test_openvla_norm_stats_are_read_by_unnorm_key_and_bad_keys_are_one_line(policy, tmp_path):
    from robosteer.vla.action_tokenizer import STATS_FILE
    from robosteer.vla.policy import VLAPolicy

    folder = tmp_path / "openvla-stats"
    policy.save(folder)
    (folder / STATS_FILE).unlink()
    cfg = json.loads((folder / "config.json").read_text())
    s = policy.stats
    other = {"q01": [q - 1 for q in s.q01], "q99": [q + 1 for q in s.q99], "mask": s.mask}
    cfg["norm_stats"] = {"libero_goal": {"action": {"q01": s.q01, "q99": s.q99, "mask": s.mask}},
                         "bridge_orig": {"action": other}}
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(RobosteerError, match="2 datasets .*bridge_orig, libero_goal.*--unnorm-key") as e:
        VLAPolicy.load(folder)
    assert "\n" not in str(e.value)
    with pytest.raises(RobosteerError, match="'nope'.*bridge_orig, libero_goal"):
        VLAPolicy.load(folder, unnorm_key="nope")
    got = VLAPolicy.load(folder, unnorm_key="libero_goal")
    assert (got.stats.q01, got.stats.q99, got.stats.mask) == (s.q01, s.q99, s.mask)
    assert VLAPolicy.load(folder, unnorm_key="bridge_orig").stats.q99 == other["q99"]
    del cfg["norm_stats"]  # OpenVLA also writes them beside the weights, one dataset here: no key needed
    (folder / "config.json").write_text(json.dumps(cfg))
    (folder / "dataset_statistics.json").write_text(json.dumps({"libero_goal": {"action": other}}))
    assert VLAPolicy.load(folder).stats.q01 == other["q01"]
    (folder / "dataset_statistics.json").unlink()
    with pytest.raises(RobosteerError, match="no action_stats.json"):
        VLAPolicy.load(folder)


def _remote_with_processor(policy, folder, processor_code=None):
    from vla_remote import TINY_PROCESSOR, make_remote, with_processor

    policy.save(folder)
    return with_processor(make_remote(folder), processor_code or TINY_PROCESSOR, size=64)


def test_a_checkpoints_own_image_processor_makes_its_pixels(policy, tmp_path):
    from robosteer.vla.policy import VLAPolicy

    folder = _remote_with_processor(policy, tmp_path / "with-processor")
    with pytest.raises(RobosteerError, match="--trust-remote-code"):
        VLAPolicy.load(folder)
    pol = VLAPolicy.load(folder, trust_remote_code=True)
    assert type(pol.processor).__name__ == "TinyImageProcessor"
    env = GoalEnv([1, 2], [0, 0])
    frames = env.observe()
    got = pol.pixels(frames)
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0  # the processor's transform, by hand
    want = (torch.nn.functional.interpolate(x, size=(64, 64), mode="area") - 0.25) / 0.5
    torch.testing.assert_close(got, want)
    assert not torch.allclose(got, policy.pixels(frames))  # not the embedded preprocessing
    b = pol.encode(frames, env.instructions)
    acts, toks, lps = pol.act(b, False)
    assert toks.shape == (2, pol.action_dim) and np.isfinite(lps).all()
    pol.save(tmp_path / "again")  # the processor travels with the folder
    assert (tmp_path / "again" / "preprocessor_config.json").is_file()
    broken = _remote_with_processor(policy, tmp_path / "broken", "import not_a_module_anywhere\n")
    with pytest.raises(RobosteerError, match="cannot load the image processor") as e:
        VLAPolicy.load(broken, trust_remote_code=True)
    assert "\n" not in str(e.value)


def test_a_sentencepiece_tokenizers_prompt_ends_with_the_empty_piece(policy):
    """OpenVLA's predict_action appends token 29871 (SentencePiece's "▁" alone) after "Out:" when the prompt does
    not end with it; a tokenizer that has the piece gets the same, the embedded one (which has not) nothing."""
    import copy

    from robosteer.vla.policy import EMPTY_PIECE, VLAPolicy

    assert policy.empty_piece is None and EMPTY_PIECE not in policy.tokenizer.get_vocab()
    tok = copy.deepcopy(policy.tokenizer)
    tok.add_tokens([EMPTY_PIECE])
    piece = tok.convert_tokens_to_ids(EMPTY_PIECE)
    model = copy.deepcopy(policy.model)
    model.language_model.resize_token_embeddings(piece + 1, mean_resizing=False)
    model.config.text_config = {**model.config.text_config, "vocab_size": piece + 1}
    sp = VLAPolicy(model, tok, policy.stats)
    plain, ended = policy.prompt_ids("press the button"), sp.prompt_ids("press the button")
    assert ended == plain + [piece] and sp.prompt_ids("press the button") == ended  # once, cached
    assert sp.actions.first_id == policy.actions.first_id  # an added token is not an action id
    env = GoalEnv([1], [0])
    b = sp.encode(env.observe(), env.instructions)
    assert int(b.input_ids[0, -1]) == piece and np.isfinite(sp.act(b, False)[2]).all()


def test_the_kv_cache_goes_by_the_name_the_installed_transformers_uses():
    """transformers 5.17 names a forward's cache ``past_key_values`` and returns ``out.past_key_values``; later
    5.x name both ``cache``: robosteer.hf_compat reads which, so both versions reuse the cache."""
    from types import SimpleNamespace

    from robosteer.hf_compat import cache_kwarg, output_cache

    def old(input_ids=None, past_key_values=None, **kw):
        return None

    def new(input_ids=None, cache=None, **kw):
        return None

    assert cache_kwarg(old) == "past_key_values" and cache_kwarg(new) == "cache"
    kv = object()
    assert output_cache(SimpleNamespace(past_key_values=kv)) is kv and output_cache(SimpleNamespace(cache=kv)) is kv
    assert output_cache(SimpleNamespace(cache=None, past_key_values=kv)) is kv


@pytest.mark.parametrize("k", [1, 2, 4])
def test_the_embedded_preprocessing_is_the_exact_mean_of_each_block(policy, k):
    """Frames k times the policy's size average k x k blocks (integer sums, one rounding), scaled to [-1, 1];
    a view with negative strides (a frame rotated 180 degrees) reads the same as its copy."""
    s = policy.image_size
    rng = np.random.default_rng(k)
    frames = rng.integers(0, 256, (3, s * k, s * k, 3), dtype=np.uint8)
    frames[0] = 255  # the extremes stay exact
    frames[1] = 0
    got = policy.pixels(frames)
    blocks = frames.astype(np.int64).reshape(3, s, k, s, k, 3).sum(axis=(2, 4))
    want = torch.from_numpy(blocks).permute(0, 3, 1, 2).float().div_(127.5 * k * k).sub_(1.0)
    assert got.shape == (3, 3, s, s) and torch.equal(got, want)
    assert float(got[0].min()) == 1.0 and float(got[1].max()) == -1.0
    rotated = frames[:, ::-1, ::-1]
    assert torch.equal(policy.pixels(rotated), policy.pixels(np.ascontiguousarray(rotated)))
