"""Data-parallel training (torch.distributed, gloo on CPU): N processes end where one process ends with the
same global batch, a killed multi-process run resumes to the uninterrupted result, and bad input (too many
processes, ranks started differently, a rank that dies) stops in one line."""

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from robosteer import dist

# float tolerance for two processes against one: the same sums in another order, through AdamW (whose
# normalised step magnifies last-bit differences of near-zero gradients to at most ~lr)
PARAM_ATOL = 2e-3


def cli(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "robosteer", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=timeout)


def ok(r):
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def metrics(run):
    return [json.loads(x) for x in (Path(run) / "metrics.jsonl").read_text().splitlines()]


def max_diff(a, b):
    assert a.keys() == b.keys()
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def planner_state(run):
    from robosteer.planners.base import load_planner

    return load_planner(str(Path(run) / "last")).model.state_dict()


def close_metrics(a, b, rel=1e-4, skip=("time", "rows_per_s", "wall")):
    """Same keys, same non-float values, floats within ``rel``."""
    assert [m["step"] for m in a] == [m["step"] for m in b]
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            if any(s in k for s in skip):
                continue
            if isinstance(x[k], float) and x[k] == x[k]:  # not NaN
                assert y[k] == pytest.approx(x[k], rel=rel, abs=1e-6), (x["step"], k)
            elif isinstance(x[k], float):
                assert y[k] != y[k], (x["step"], k)
            else:
                assert x[k] == y[k], (x["step"], k)


@pytest.fixture(scope="module")
def sft_data(tmp_path_factory):
    from robosteer.sft.dataset import build_dataset

    d = tmp_path_factory.mktemp("dist") / "data"
    build_dataset(d, ("ButtonUnmask", "ButtonUnmaskSwap"), episodes_per_task=16, val_episodes_per_task=4)
    return d


@pytest.fixture(scope="module")
def warm(tmp_path_factory):
    from robosteer.planners.tiny import TinyConfig, TinyPlanner

    d = tmp_path_factory.mktemp("dist") / "warm"
    TinyPlanner(TinyConfig(d_model=32, n_layers=1, n_heads=2, constrained=True, max_new_tokens=40)).save(d)
    return d


def _sft(data, out, *extra):
    return ("sft", "train", "--data", data, "--out", out, "--preset", "quick", "--batch-size", 8, *extra)


# ------------------------------------------------------------------------------------------ one process
def test_one_process_world_is_transparent():
    w = dist.world()
    assert (w.rank, w.size, w.main) == (0, 1, True) and w.shard(5) == [0, 1, 2, 3, 4]
    assert dist.sum_([1, 2.5]) == [1.0, 2.5] and dist.gather("x") == ["x"] and dist.gather_shards([3, 4], 2) == [3, 4]
    assert dist.interleave([[0, 2, 4], [1, 3]], 5) == [0, 1, 2, 3, 4]  # the inverse of World.shard
    two = [dist.World(r, 2).shard(7) for r in range(2)]
    assert two == [[0, 2, 4, 6], [1, 3, 5]] and dist.interleave(two, 7) == list(range(7))
    assert dist.strip_devices(["train", "--devices", "2", "--out", "r", "--devices=3"]) == ["train", "--out", "r"]
    p = torch.nn.Parameter(torch.ones(2))
    dist.sync_grads([p])
    assert p.grad is None  # nothing to sum in one process, and no gradient invented


# ------------------------------------------------------------------------------------------ equal to one process
def test_two_process_sft_equals_one_process_with_the_same_global_batch(sft_data, tmp_path):
    common = ("--steps", 6, "--eval-every", 3, "--save-every", 3)
    ok(cli(*_sft(sft_data, tmp_path / "one", *common)))
    r = ok(cli(*_sft(sft_data, tmp_path / "two", *common, "--devices", 2)))
    assert r.stdout.count("checkpoint") == 1  # rank 0 alone prints
    assert max_diff(planner_state(tmp_path / "one"), planner_state(tmp_path / "two")) < 1e-5
    close_metrics(metrics(tmp_path / "one"), metrics(tmp_path / "two"), rel=1e-6)
    assert sorted(p.name for p in (tmp_path / "two" / "checkpoints").iterdir()) == ["000003", "000006"]


def test_two_process_lora_sft_of_an_hf_checkpoint_equals_one_process(sft_data, tmp_path):
    """The hf backend (a random tiny Qwen2.5-VL, LoRA) through the same share-and-sum path."""
    pytest.importorskip("peft")
    from safetensors.torch import load_file

    ok(cli("hf", "tiny-model", "--out", tmp_path / "qwen"))
    common = ("--planner", "hf", "--model", tmp_path / "qwen", "--steps", 3, "--eval-every", 3, "--save-every", 3)
    ok(cli(*_sft(sft_data, tmp_path / "one", *common)))
    ok(cli(*_sft(sft_data, tmp_path / "two", *common, "--devices", 2)))
    a, b = (load_file(str(tmp_path / r / "last" / "adapter" / "adapter_model.safetensors")) for r in ("one", "two"))
    assert max_diff(a, b) < 1e-5 and max(float(v.abs().max()) for v in a.values()) > 0
    close_metrics(metrics(tmp_path / "one"), metrics(tmp_path / "two"), rel=1e-5)


# PPO's value baseline gives every call an advantage with a random planner. GRPO's groups on ButtonUnmaskSwap
# are all equal (every episode ends at the same progress), so both ranks must drop the same groups and stop
# drawing together; on easy PatternLock at temperature 1.5 a random planner sometimes presses the first button,
# so some groups have mixed rewards: the ranks keep the same ones, and their advantages move the weights.
RL_CASES = {
    "ppo": ("--algo", "ppo", "--task", "ButtonUnmaskSwap", "--steps", 2, "--max-groups-drawn", 4),
    "grpo-equal-groups": ("--algo", "grpo", "--task", "ButtonUnmaskSwap", "--steps", 1, "--max-groups-drawn", 4),
    "grpo-mixed-groups": ("--algo", "grpo", "--task", "PatternLock", "--difficulty", "easy", "--temperature", 1.5,
                          "--steps", 1, "--max-groups-drawn", 6),
}


@pytest.mark.parametrize("case", list(RL_CASES))
def test_two_process_rl_equals_one_process(warm, tmp_path, case):
    steps = RL_CASES[case][RL_CASES[case].index("--steps") + 1]
    common = ("train", "--init", f"ckpt:{warm}", *RL_CASES[case], "-k", 2 if case != "grpo-mixed-groups" else 4,
              "--groups", 2, "--eval-every", steps, "--eval-episodes", 3, "--save-every", 1, "--device", "cpu",
              "--lr", 1e-3)
    ok(cli(*common, "--out", tmp_path / "one"))
    ok(cli(*common, "--out", tmp_path / "two", "--devices", 2))
    a, b = metrics(tmp_path / "one"), metrics(tmp_path / "two")
    assert [m.get("rewards") for m in a] == [m.get("rewards") for m in b]  # the same episodes
    close_metrics(a, b)
    assert max_diff(planner_state(tmp_path / "one"), planner_state(tmp_path / "two")) < 1e-5
    if case != "grpo-equal-groups":
        assert all(m["optimizer_stepped"] == 1 for m in a[1:])
        assert max_diff(planner_state(tmp_path / "one"), load_init(warm)) > 1e-4  # it did train
    if case == "grpo-mixed-groups":
        assert 0 < a[-1]["groups_kept"] < a[-1]["groups_drawn"]  # some groups kept, some dropped


def load_init(warm):
    from robosteer.planners.base import load_planner

    return load_planner(str(warm)).model.state_dict()


def test_rl_step_on_each_ranks_share_of_the_groups_adds_up_to_the_whole_batch(warm):
    """What the ranks compute, in one process: GRPO's loss on two shares of the kept groups, each divided by
    every kept episode, gives gradients that sum to the whole batch's (mixed rewards set by hand)."""
    from robosteer.planners.base import load_planner
    from robosteer.rl.config import RLConfig
    from robosteer.rl.trainer import collect_groups, rl_step

    planner = load_planner(f"ckpt:{warm}")
    cfg = RLConfig(init="x", task="ButtonUnmaskSwap", group_size=3, groups_per_step=4, max_groups_drawn=4,
                   dynamic_sampling=False, lr=1e-3)
    groups, info = collect_groups(planner, cfg, 0)
    assert info["groups_kept"] == len(groups) == 4
    for i, g in enumerate(groups):
        g.rewards = [0.0, 0.5, 1.0] if i % 2 else [1.0, 0.0, 0.25]
    params = planner.trainable_parameters()
    opt = torch.optim.SGD(params, lr=0.0)

    def grads(gs, n):
        out = rl_step(planner, None, None, opt, None, gs, cfg, n)
        return [p.grad.clone() for p in params], out

    whole, m = grads(groups, 12)
    a, ma = grads(groups[0::2], 12)
    b, mb = grads(groups[1::2], 12)
    assert m["grad_norm"] > 0
    assert max(float((w - x - y).abs().max()) for w, x, y in zip(whole, a, b)) < 1e-6
    assert m["loss"] == pytest.approx(ma["loss"] + mb["loss"], abs=1e-6)


def test_two_process_vla_and_video_training_equal_one_process(bc_policy, tmp_path):
    from safetensors.torch import load_file

    from robosteer.diffusion.model import VideoPlanner

    # one group of 8 episodes from 8 states a draw (the paper's grouping): mixed rewards in a few draws
    vla = ("vla", "train", "--policy", bc_policy, "--tasks", "press_button", "--rollouts", 8, "--group-by", "batch",
           "--steps", 2, "--save-every", 1, "--max-draws", 4, "--lr", 0.05, "--seed", 3, "--eval-every", 2,
           "--eval-states", 4, "--bc-steps", 2, "--bc-demos", 2)
    ok(cli(*vla, "--out", tmp_path / "vla1"))
    ok(cli(*vla, "--out", tmp_path / "vla2", "--devices", 2))
    a, b = metrics(tmp_path / "vla1"), metrics(tmp_path / "vla2")
    assert any(m.get("optimizer_stepped") for m in a), "no step kept a group with mixed rewards"
    assert [m.get("rewards") for m in a] == [m.get("rewards") for m in b]
    close_metrics(a, b)
    wa, wb = (load_file(str(tmp_path / r / "last" / "module.safetensors")) for r in ("vla1", "vla2"))
    assert max_diff(wa, wb) < 1e-4

    video = ("video", "train", "--preset", "quick", "--tasks", "press_button,red_in_bin", "--episodes-per-task", 2,
             "--size", 16, "--channels", "8,16", "--embed-dim", 16, "--frames", 3, "--steps", 4, "--batch", 4,
             "--warmup", 2, "--eval-every", 2, "--save-every", 2, "--val-episodes", 1)
    ok(cli(*video, "--out", tmp_path / "v1"))
    ok(cli(*video, "--out", tmp_path / "v2", "--devices", 2))
    close_metrics(metrics(tmp_path / "v1"), metrics(tmp_path / "v2"))
    va, vb = (VideoPlanner.load(tmp_path / r / "last").trainable_state() for r in ("v1", "v2"))
    # Adam turns float-order differences in near-zero gradients into steps of ~lr on a few weights, so the
    # largest difference says little; the two runs' distance against how far training moved the weights does
    # (0.0017 against 0.63 here)
    from robosteer.diffusion.train import build_model, config_of

    vcfg = config_of(tmp_path / "v1")
    suite = vcfg.make_suite()
    init = build_model(vcfg, suite, suite.parse_tasks(vcfg.tasks)).trainable_state()

    def dist_(a, b):
        return float(sum(((a[k].double() - b[k].double()) ** 2).sum() for k in a)) ** 0.5

    assert dist_(va, init) > 0.1 and dist_(va, vb) < 0.02 * dist_(va, init)
    assert (tmp_path / "v2" / "samples.png").exists()


# ------------------------------------------------------------------------------------------ kill, resume
def _rank_pids(rank):
    """Processes of this user whose environment says RANK=rank (a torchrun worker)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            env = (d / "environ").read_bytes().split(b"\0")
            cmd = (d / "cmdline").read_bytes()
        except OSError:
            continue
        if f"RANK={rank}".encode() in env and b"robosteer" in cmd and b"ROBOSTEER_TEST_KILL=1" in env:
            out.append(int(d.name))
    return out


def test_a_rank_that_dies_stops_the_run_in_one_line_and_resume_gives_the_uninterrupted_result(sft_data, tmp_path):
    common = ("--steps", 24, "--eval-every", 0, "--save-every", 4)
    ok(cli(*_sft(sft_data, tmp_path / "full", *common, "--devices", 2)))
    run = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "robosteer", *map(str, _sft(sft_data, run, *common, "--devices", 2))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "ROBOSTEER_TEST_KILL": "1"})
    deadline = time.time() + 120
    while not (run / "last").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    pids = _rank_pids(1)
    assert pids and proc.poll() is None, "the run ended before it could be killed"
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "rank 1 was killed by SIGKILL" in lines[0] and "--resume" in lines[0], err
    from robosteer.runs import last_step

    stopped = last_step(run)
    assert 4 <= stopped < 24 and (run / "last" / "train_state.pt").exists()  # the last checkpoint is intact
    # resumed with another number of processes (one): the checkpoint does not depend on N
    ok(cli(*_sft(sft_data, run, *common, "--resume")))
    assert max_diff(planner_state(tmp_path / "full"), planner_state(run)) < PARAM_ATOL
    close_metrics(metrics(tmp_path / "full"), metrics(run), rel=1e-5)


# ------------------------------------------------------------------------------------------ bad input
def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_too_many_processes_and_differing_settings_are_one_line_errors(sft_data, warm, tmp_path):
    r = cli(*_sft(sft_data, tmp_path / "a", "--steps", 2, "--batch-size", 1, "--devices", 2))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr
    assert "2 processes but 1 rows per step" in r.stderr and not (tmp_path / "a").exists()
    r = cli("train", "--init", f"ckpt:{warm}", "--out", tmp_path / "r", "--groups", 2, "--ray-workers", 1,
            "--devices", 2, env={"ROBOSTEER_RAY_ADDRESS": ""})
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "ray start --head" in r.stderr, r.stderr
    r = cli("train", "--init", f"ckpt:{warm}", "--out", tmp_path / "r", "--groups", 2, "--ray-workers", 1,
            env={"ROBOSTEER_RAY_ADDRESS": f"127.0.0.1:{_free_port()}"})  # nothing listens there
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "no Ray cluster answers" in r.stderr
    r = cli(*_sft(sft_data, tmp_path / "b", "--devices", 0))
    assert r.returncode == 2 and "--devices must be >= 1" in r.stderr
    r = cli("demo", "--preset", "quick", "--out", tmp_path / "demo", env={"WORLD_SIZE": "2"})
    assert r.returncode == 2 and "without torchrun" in r.stderr and not (tmp_path / "demo").exists()
    # two ranks started by hand (as on two hosts), with different learning rates
    env = {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(29500 + os.getpid() % 1000), "WORLD_SIZE": "2"}
    args = [sys.executable, "-m", "robosteer", *map(str, _sft(sft_data, tmp_path / "c", "--steps", 2))]
    p0 = subprocess.Popen(args, stderr=subprocess.PIPE, text=True, env={**os.environ, **env, "RANK": "0"})
    p1 = subprocess.Popen(args + ["--lr", "1e-4"], stderr=subprocess.PIPE, text=True,
                          env={**os.environ, **env, "RANK": "1", "LOCAL_RANK": "1"})
    e0, e1 = p0.communicate(timeout=120)[1], p1.communicate(timeout=120)[1]
    assert p0.returncode == p1.returncode == 2
    assert e0.strip().count("\n") == 0 and "rank 1 differs from rank 0 in lr" in e0, e0
    assert e1.strip() == ""  # one line in all
    assert not (tmp_path / "c").exists()


# ------------------------------------------------------------------------------------------ with Ray
def test_ranks_drive_their_own_workers_on_one_ray_cluster(warm, tmp_path):
    """Learners on two ranks, rollout workers on one Ray cluster (ROBOSTEER_RAY_ADDRESS): the same steps as one
    process with the local driver."""
    pytest.importorskip("ray")
    import shutil
    import tempfile

    ray_cli = Path(sys.executable).with_name("ray")
    port = 20000 + os.getpid() % 20000
    # its own (short: unix sockets live there) temp dir, so the cluster's address file does not make a later
    # ray.init() in another test try to join this cluster once it is gone
    temp = tempfile.mkdtemp(prefix="rs-ray-", dir="/tmp")
    # Ray with token authentication (the default from 2.5x) needs one token on the head and every client
    token = Path(temp) / "token"
    token.write_text(secrets.token_hex(32))
    address = {"ROBOSTEER_RAY_ADDRESS": f"127.0.0.1:{port}", "RAY_AUTH_TOKEN_PATH": str(token)}
    head = subprocess.Popen([str(ray_cli), "start", "--head", "--block", "--num-cpus", "2", "--port", str(port),
                             "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0", **address})
    try:
        common = ("train", "--init", f"ckpt:{warm}", "--task", "ButtonUnmaskSwap", "--algo", "ppo", "--steps", 1,
                  "-k", 2, "--groups", 2, "--max-groups-drawn", 2, "--eval-every", 0, "--save-every", 1,
                  "--device", "cpu", "--lr", 1e-3)
        ok(cli(*common, "--out", tmp_path / "local"))
        ok(cli(*common, "--out", tmp_path / "ray", "--devices", 2, "--ray-workers", 1, env=address, timeout=600))
        from ray import exceptions as ray_errors

        if hasattr(ray_errors, "AuthenticationError"):  # a client without the cluster's token: one line
            other = Path(temp) / "other-token"
            other.write_text("0" * 64)
            r = cli(*common, "--out", tmp_path / "no-token", "--ray-workers", 1,
                    env={**address, "RAY_AUTH_TOKEN_PATH": str(other)})
            assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr[-2000:]
            assert "cannot join the Ray cluster" in r.stderr
    finally:
        head.terminate()
        head.wait(timeout=60)
        shutil.rmtree(temp, ignore_errors=True)
    a, b = metrics(tmp_path / "local"), metrics(tmp_path / "ray")
    assert [m["rewards"] for m in a] == [m["rewards"] for m in b]
    close_metrics(a, b)
    assert max_diff(planner_state(tmp_path / "local"), planner_state(tmp_path / "ray")) < 1e-5
