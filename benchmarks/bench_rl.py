"""GRPO step time on the CPU and what the lock-step batched driver buys, measured side by side in one run.

* ``speed`` (the default section): training episodes per second of GRPO at the study's settings (16 groups of
  8, at most 48 drawn, temperature 0.7, the frame memory frozen) for this tree and for a reference commit
  checked out in a git worktree or given as a folder (``--against``, default the code before the faster
  decode loop), run in alternating child processes on the same planner, seeds and thread count, each step
  split into env / generate / learn / other;
* ``grpo_step``: full GRPO optimizer steps (rollouts of B groups of K episodes, DAPO filtering, the clipped
  loss, AdamW) at K=8, B=8 by default on ButtonUnmaskSwap, with the time split into env / generate / learn;
* ``shared_memory``: the same GRPO steps (same seeds, so the same rewards) with the tiny planner building
  the frame memory once per distinct request and letting every row that reads it attend to that one copy
  (the default: a group's K first calls are identical) and once per request (``TinyPlanner.share_memory =
  False``);
* ``frame_cache``: the same GRPO steps with the tiny planner keeping frame encodings on the frames and, the
  frame memory frozen (``--freeze memory``, the study preset's setting), frame memories on the requests
  (``TinyPlanner.cache_frames``, the default) against rebuilding them on every call (``False``, as before),
  for ``freeze`` none and memory;
* ``frames``: the same GRPO steps (temperature 0.7; same seeds, so the same rewards) with episodes in the same
  drawn state sharing one frame (``MemTableVecEnv.share_frames``, the default: drawn, pooled, digested and
  encoded once) and with every episode drawing its own, with the frames delivered and drawn a step;
* ``downsample``: the frame pooling (256 -> 64 px) against the plain one-``sum`` version it replaced;
* ``batched`` vs ``per_episode``: the same sampled rollouts (same seeds, same per-episode sample seeds, so the
  same outputs) run by the lock-step driver (one ``generate`` answers every pending request) and with one
  planner call per episode (each episode rolled out alone). Ratios inside one run are the figure to trust.

The planner is a checkpoint (``--planner ckpt:runs/sft/last``), or a fresh default-size tiny planner with
constrained decoding when none is given (same compute per token; its outputs are always well-formed).

Usage: python benchmarks/bench_rl.py --planner ckpt:PATH [--against REF] [--rounds 2] [--speed-steps 2]
                                     [--threads 2] [--sections speed,shared,cache,downsample,driver]
                                     [--json benchmarks/results/rl.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REFERENCE = "79c97a6"  # the code before the faster decode loop and learner

# runs in a child process with PYTHONPATH set to the source tree under test
_CHILD = """
import json, sys, time, torch
from robosteer.rl.config import RLConfig
from robosteer.rl.trainer import train_rl
a = json.loads(sys.argv[1])
torch.set_num_threads(a["threads"])
lv = a.get("levers") or {}
kw = {k: lv[k] for k in ("draw_all", "procs", "minibatch") if k in lv}
if "graph" in lv:
    from robosteer.planners.tiny import TinyPlanner
    TinyPlanner.graph_decode = lv["graph"]
cfg = RLConfig(algo="grpo", init="ckpt:" + a["init"], task=a["task"], steps=a["steps"], group_size=a["k"],
               groups_per_step=a["groups"], max_groups_drawn=3 * a["groups"], temperature=0.7, freeze="memory",
               eval_every=0, save_every=a["steps"], device=a.get("device", "cpu"), threads=a["threads"],
               seed=a["seed"], **kw)
t0 = time.perf_counter()
train_rl(cfg, a["out"])
ms = [json.loads(x) for x in open(a["out"] + "/metrics.jsonl").read().splitlines()]
try:
    from robosteer.planners.graphs import GraphSteps
    captures = GraphSteps.total_captures
except ImportError:  # a reference tree from before the graph decode
    captures = 0
print("RESULT " + json.dumps({"wall_s": time.perf_counter() - t0, "steps": [m for m in ms if "reward_mean" in m],
                              "graph_captures": captures}))
"""


def _planner_path(spec: str | None, tmp: Path) -> str:
    if spec:
        return spec[len("ckpt:"):] if spec.startswith("ckpt:") else spec
    from robosteer.planners.tiny import TinyConfig, TinyPlanner

    path = tmp / "fresh"
    TinyPlanner(TinyConfig(constrained=True)).save(path)
    return str(path)


def _reference_tree(ref: str, tmp: Path) -> Path:
    """The reference's checkout: a folder given as ``ref`` (holding ``src/robosteer``; where this copy of the
    repository has no git history, e.g. ``git archive REF src | tar -x -C DIR`` made elsewhere), or a git worktree
    of the ref made in ``tmp``."""
    given = Path(ref)
    if given.is_dir():
        if not (given / "src" / "robosteer").is_dir():
            raise SystemExit(f"--against {ref}: a reference folder must hold src/robosteer")
        return given
    tree = tmp / f"ref-{ref}"
    made = subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-f", str(tree), ref],
                          capture_output=True, text=True)
    if made.returncode != 0:
        raise SystemExit(f"--against {ref}: cannot check it out ({made.stderr.strip().splitlines()[-1]})")
    return tree


def _child_steps(src: Path, args: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(src), os.environ.get("PYTHONPATH", "")) if p)}
    out = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(args)], env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"the GRPO run under {src} failed:\n{out.stderr[-2000:]}")
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


LEVERS_OFF = {"graph": "never", "draw_all": False, "procs": 0, "minibatch": 64}  # the GPU loop's levers, all off


def speed_comparison(init: str, against: str, rounds: int, steps: int, groups: int, k: int, threads: int,
                     task: str, tmp: Path, device: str = "cpu", levers: dict | None = None, skip: int = 0) -> dict:
    """Episodes per second of this tree against ``against``, alternating child runs (``rounds`` each).
    ``against="off"``: this tree with the GPU loop's levers off (``LEVERS_OFF``) is the reference; the current
    runs use ``levers``. ``skip``: leave each run's first steps out of the figures (start-up)."""
    if against == "off":  # also: the current levers on the reference's draws (the same episodes: same rewards)
        trees = {"reference": (REPO / "src", LEVERS_OFF), "current": (REPO / "src", levers or {})}
        if (levers or {}).get("draw_all"):
            trees["same_draws"] = (REPO / "src", {**levers, "draw_all": False, "minibatch": LEVERS_OFF["minibatch"]})
    else:
        trees = {"reference": (_reference_tree(against, tmp) / "src", {}), "current": (REPO / "src", levers or {})}
    runs: dict[str, list] = {name: [] for name in trees}
    for r in range(rounds):
        for name, (src, lv) in trees.items():
            args = {"init": init, "task": task, "steps": steps, "k": k, "groups": groups, "threads": threads,
                    "seed": 0, "out": str(tmp / f"speed-{name}-{r}"), "device": device, "levers": lv}
            runs[name].append(_child_steps(src, args))
            print(f"  {name} round {r + 1}: {runs[name][-1]['wall_s']:.1f}s", flush=True)
    out: dict = {"against": against, "rounds": rounds, "steps_per_run": steps, "groups": groups, "group_size": k,
                 "threads": threads, "device": device, "levers": {n: lv for n, (_, lv) in trees.items()},
                 "settings": "temperature 0.7, --freeze memory, at most 3 x groups drawn"}
    out["skipped_first_steps"] = skip
    for name, rs in runs.items():
        ms = [m for r in rs for m in r["steps"][skip:]]  # the first steps pay for start-up (workers, graphs)
        t = sum(m["time_step_s"] for m in ms)
        gen = sum(m["time_generate_s"] for m in ms)
        env = sum(m["time_env_s"] for m in ms)
        learn = sum(m["time_learn_s"] for m in ms)
        drawn = sum(m["groups_drawn"] for m in ms) * k
        kept = sum(m["groups_kept"] for m in ms) * k
        out[name] = {"steps": len(ms), "episodes_drawn": drawn, "episodes_kept": kept, "time_s": t,
                     "episodes_per_s": drawn / t, "kept_episodes_per_s": kept / t,
                     "split_s_per_step": {"env": env / len(ms), "generate": gen / len(ms), "learn": learn / len(ms),
                                          "other": (t - env - gen - learn) / len(ms)},
                     "planner_calls_per_step": sum(m["planner_calls"] for m in ms) / len(ms),
                     "rewards_sha256": _digest([m["rewards"] for m in ms]),
                     "graph_captures": [r.get("graph_captures", 0) for r in rs]}
    out["speedup_episodes_per_s"] = out["current"]["episodes_per_s"] / out["reference"]["episodes_per_s"]
    out["same_rewards"] = out["current"]["rewards_sha256"] == out["reference"]["rewards_sha256"]
    if "same_draws" in out:
        out["same_draws_same_rewards"] = out["same_draws"]["rewards_sha256"] == out["reference"]["rewards_sha256"]
        out["speedup_same_draws"] = out["same_draws"]["episodes_per_s"] / out["reference"]["episodes_per_s"]
    return out


def _digest(rewards: list[list[float]]) -> str:
    """Every episode's reward of every step, as one digest (equal digests: the same rollouts)."""
    import hashlib

    return hashlib.sha256(json.dumps(rewards).encode()).hexdigest()


def shared_memory_comparison(init: str, groups: int, k: int, steps: int, task: str, tmp: Path) -> dict:
    from robosteer.planners.tiny import TinyPlanner

    grpo_steps(init, groups, k, 1, task, tmp / "warm-up")  # first-use costs (imports, allocator) out of both
    out = {}
    for mode in ("per_request", "shared"):
        TinyPlanner.share_memory = mode == "shared"
        try:
            out[mode] = grpo_steps(init, groups, k, steps, task, tmp / f"run-{mode}")
        finally:
            TinyPlanner.share_memory = True
    out["speedup_step"] = out["per_request"]["time_step_s"] / out["shared"]["time_step_s"]
    out["same_rewards"] = out["per_request"]["rewards"] == out["shared"]["rewards"]
    return out


def frame_cache_comparison(init: str, groups: int, k: int, steps: int, task: str, tmp: Path) -> dict:
    from robosteer.planners.tiny import TinyPlanner

    out = {}
    for freeze in ("none", "memory"):
        row = {}
        for mode in ("rebuild", "cached"):
            TinyPlanner.cache_frames = mode == "cached"
            try:
                row[mode] = grpo_steps(init, groups, k, steps, task, tmp / f"cache-{freeze}-{mode}", freeze=freeze,
                                       temperature=0.7)
            finally:
                TinyPlanner.cache_frames = True
        row["speedup_step"] = row["rebuild"]["time_step_s"] / row["cached"]["time_step_s"]
        row["speedup_generate"] = row["rebuild"]["time_generate_s"] / row["cached"]["time_generate_s"]
        row["speedup_learn"] = row["rebuild"]["time_learn_s"] / row["cached"]["time_learn_s"]
        row["same_rewards"] = row["rebuild"]["rewards"] == row["cached"]["rewards"]
        out[f"freeze_{freeze}"] = row
    return out


def downsample_comparison(n: int = 500) -> dict:
    import numpy as np

    from robosteer.planners.prompt import downsample

    def plain(image, size):  # the version it replaced
        f = image.shape[0] // size
        total = image.reshape(size, f, size, f, 3).sum(axis=(1, 3), dtype=np.uint32)
        return ((total + (f * f) // 2) // (f * f)).astype(np.uint8)

    frames = np.random.default_rng(0).integers(0, 256, (n, 256, 256, 3), dtype=np.uint8)
    out, pooled = {}, {}
    for name, fn in (("plain", plain), ("strided", downsample)):
        t0 = time.perf_counter()
        pooled[name] = [fn(f, 64) for f in frames]
        out[name] = {"ms_per_frame": (time.perf_counter() - t0) / n * 1e3}
    out["same"] = all((a == b).all() for a, b in zip(pooled["plain"], pooled["strided"]))
    out["speedup"] = out["plain"]["ms_per_frame"] / out["strided"]["ms_per_frame"]
    return out


def grpo_steps(init: str, groups: int, k: int, steps: int, task: str, out: Path, **kw) -> dict:
    from robosteer.rl.config import RLConfig
    from robosteer.rl.trainer import train_rl

    cfg = RLConfig(algo="grpo", init=f"ckpt:{init}", task=task, steps=steps, group_size=k, groups_per_step=groups,
                   max_groups_drawn=groups, eval_every=0, save_every=steps, device="cpu", **kw)
    t0 = time.perf_counter()
    train_rl(cfg, out)
    wall = time.perf_counter() - t0
    ms = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    ms = [m for m in ms if "reward_mean" in m]
    keys = ("time_env_s", "time_generate_s", "time_learn_s", "time_step_s")
    return {"groups": groups, "group_size": k, "steps": len(ms), "wall_s": wall,
            **{k_: sum(m[k_] for m in ms) / len(ms) for k_ in keys},
            "episodes_per_step": groups * k, "planner_calls_per_step": sum(m["planner_calls"] for m in ms) / len(ms),
            "rewards": [m["rewards"] for m in ms]}


def shared_frames_comparison(init: str, groups: int, k: int, steps: int, task: str, tmp: Path) -> dict:
    """GRPO steps at temperature 0.7 with episodes in the same drawn state sharing one frame
    (``MemTableVecEnv.share_frames``, the default) and with every episode drawing its own: the same seeds, so the
    same rewards; the envs in this process, where the frames delivered and drawn are counted."""
    import robosteer.envs.memtable.env as env_mod

    real = env_mod.render_distinct
    counts = {"frames": 0, "drawn": 0}

    def counting(world, idx=None, share=True):
        imgs, which = real(world, idx, share)
        counts["frames"] += len(which)
        counts["drawn"] += len(imgs)
        return imgs, which

    grpo_steps(init, groups, k, 1, task, tmp / "frames-warm-up", temperature=0.7)
    out = {}
    env_mod.render_distinct = counting
    try:
        for mode in ("each_drawn", "shared"):
            env_mod.MemTableVecEnv.share_frames = mode == "shared"
            counts.update(frames=0, drawn=0)
            row = grpo_steps(init, groups, k, steps, task, tmp / f"frames-{mode}", temperature=0.7)
            row["frames_per_step"], row["frames_drawn_per_step"] = counts["frames"] / steps, counts["drawn"] / steps
            out[mode] = row
    finally:
        env_mod.render_distinct = real
        env_mod.MemTableVecEnv.share_frames = True
    for part in ("step", "env", "generate"):
        out[f"speedup_{part}"] = out["each_drawn"][f"time_{part}_s"] / out["shared"][f"time_{part}_s"]
    out["same_rewards"] = out["each_drawn"]["rewards"] == out["shared"]["rewards"]
    return out


def driver_comparison(init: str, n: int, task: str) -> dict:
    from robosteer.planners.base import load_planner
    from robosteer.rollout import RolloutConfig, RolloutStats, rollout

    planner = load_planner(init)
    cfg = RolloutConfig(sample=True)
    seeds = list(range(n))
    sample_seeds = [1000 + s for s in seeds]
    rollout(task, seeds[:2], planner, cfg, sample_seeds=sample_seeds[:2])  # warm-up
    out = {}
    for mode in ("batched", "per_episode"):
        stats = RolloutStats()
        t0 = time.perf_counter()
        if mode == "batched":
            res = rollout(task, seeds, planner, cfg, stats=stats, sample_seeds=sample_seeds)
        else:
            res = [rollout(task, [s], planner, cfg, stats=stats, sample_seeds=[ss])[0]
                   for s, ss in zip(seeds, sample_seeds)]
        wall = time.perf_counter() - t0
        out[mode] = {"episodes": n, "wall_s": wall, "episodes_per_s": n / wall,
                     "generate_calls": stats.planner_calls, "requests": stats.planner_requests,
                     "generate_s": stats.generate_s, "mean_progress": sum(r.progress for r in res) / n}
    out["speedup"] = out["per_episode"]["wall_s"] / out["batched"]["wall_s"]
    out["same_outcomes"] = out["batched"]["mean_progress"] == out["per_episode"]["mean_progress"]
    return out


def decode_comparison(init: str, n: int, task: str, device: str, temperature: float = 0.7) -> dict:
    """The tiny planner's on-device decode (``graph_decode``) against the host loop on the same requests (every
    call of ``n`` sampled episodes, one batch): tokens, log-probabilities and time per batch, greedy and seeded
    sampling."""
    import torch

    from robosteer.planners.base import load_planner
    from robosteer.rollout import RolloutConfig, rollout

    planner = load_planner(init).to(device)
    rec: list = []
    rollout(task, list(range(n)), planner, RolloutConfig(sample=True, temperature=temperature), record=rec,
            sample_seeds=[7000 + s for s in range(n)])
    reqs = [r for ep in rec for r, _ in ep]
    out: dict = {"requests": len(reqs), "device": device}
    for sample in (False, True):
        seeds = list(range(len(reqs))) if sample else None
        got, times = {}, {}
        for mode in ("never", "always" if device == "cpu" else "cuda") * 2:  # the second pass is timed
            planner.graph_decode = mode
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            got[mode] = planner.generate(reqs, sample=sample, temperature=temperature, seeds=seeds)
            times[mode] = time.perf_counter() - t0
        host, dev = got["never"], got["always" if device == "cpu" else "cuda"]
        same = [a.token_ids == b.token_ids for a, b in zip(host, dev)]
        diffs = [abs(x - y) for a, b, s_ in zip(host, dev, same) if s_ for x, y in zip(a.logprobs, b.logprobs)]
        out["sampled" if sample else "greedy"] = {
            "same_tokens": sum(same), "of": len(same), "max_logprob_diff": max(diffs, default=0.0),
            "host_loop_s": times["never"], "graph_s": times["always" if device == "cpu" else "cuda"],
            "speedup": times["never"] / times["always" if device == "cpu" else "cuda"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--planner", default=None)
    ap.add_argument("--task", default="ButtonUnmaskSwap")
    ap.add_argument("--groups", type=int, default=8, help="groups per step (the older sections)")
    ap.add_argument("--group-size", type=int, default=8)
    ap.add_argument("--steps", type=int, default=2, help="GRPO steps per run (the older sections)")
    ap.add_argument("--episodes", type=int, default=64, help="episodes for the driver comparison")
    ap.add_argument("--sections", default="speed", help="comma-separated: speed, shared, cache, downsample, driver, decode, frames")
    ap.add_argument("--against", default=REFERENCE, help="git ref of the reference code, a folder holding its "
                                                        "src/, or off: this tree with the GPU loop's levers off "
                                                        "(speed)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating runs per tree (speed)")
    ap.add_argument("--speed-steps", type=int, default=2, help="GRPO steps per run (speed)")
    ap.add_argument("--speed-groups", type=int, default=16, help="groups per step (speed; the study's 16)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (speed)")
    ap.add_argument("--device", default="cpu", help="cpu | cuda (speed)")
    ap.add_argument("--procs", type=int, default=0, help="env worker processes of the current runs (speed)")
    ap.add_argument("--draw-all", action="store_true", help="the current runs draw the DAPO budget at once (speed)")
    ap.add_argument("--minibatch", type=int, default=64, help="the current runs' learner chunk (speed)")
    ap.add_argument("--skip-steps", type=int, default=0, help="first steps of each run left out (start-up; speed)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    import torch

    sections = set(a.sections.split(","))
    unknown = sections - {"speed", "shared", "cache", "downsample", "driver", "decode", "frames"}
    if unknown:
        raise SystemExit(f"unknown --sections {sorted(unknown)}")
    res: dict = {"benchmark": "rl", "planner": a.planner or "fresh tiny (constrained)", "task": a.task,
                 "torch_threads": torch.get_num_threads(),
                 "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                             "python": platform.python_version(), "torch": torch.__version__}}
    if a.device == "cuda" and torch.cuda.is_available():
        res["machine"]["gpu"] = torch.cuda.get_device_name()
    with tempfile.TemporaryDirectory() as t:
        init = _planner_path(a.planner, Path(t))
        try:
            if "speed" in sections:
                sp = res["speed"] = speed_comparison(init, a.against, a.rounds, a.speed_steps, a.speed_groups,
                                                     a.group_size, a.threads, a.task, Path(t), a.device,
                                                     {"graph": "cuda", "draw_all": a.draw_all, "procs": a.procs,
                                                      "minibatch": a.minibatch},
                                                     a.skip_steps)
                for name in [n for n in ("reference", "current", "same_draws") if n in sp]:
                    r = sp[name]
                    sl = r["split_s_per_step"]
                    print(f"{name:10s} ({a.against if name == 'reference' else 'this tree'}): "
                          f"{r['episodes_per_s']:.2f} episodes/s ({r['kept_episodes_per_s']:.2f} kept); a step "
                          f"{r['time_s'] / r['steps']:.1f}s = env {sl['env']:.1f} + generate {sl['generate']:.1f} + "
                          f"learn {sl['learn']:.1f} + other {sl['other']:.1f}")
                print(f"speed-up {sp['speedup_episodes_per_s']:.2f}x; same rewards: {sp['same_rewards']}")
                if "same_draws" in sp:
                    print(f"the levers on the reference's draws: {sp['speedup_same_draws']:.2f}x; same rewards: "
                          f"{sp['same_draws_same_rewards']}")
            if "shared" in sections:
                shared = res["shared_memory"] = shared_memory_comparison(init, a.groups, a.group_size, a.steps,
                                                                         a.task, Path(t))
                step = res["grpo_step"] = shared["shared"]
                pr = shared["per_request"]
                print(f"GRPO step (K={a.group_size}, B={a.groups}): {step['time_step_s']:.1f}s = env "
                      f"{step['time_env_s']:.1f}s + generate {step['time_generate_s']:.1f}s + learn "
                      f"{step['time_learn_s']:.1f}s")
                print(f"  memory once per request: {pr['time_step_s']:.1f}s: shared {shared['speedup_step']:.2f}x; "
                      f"same rewards: {shared['same_rewards']}")
            if "cache" in sections:
                cache = res["frame_cache"] = frame_cache_comparison(init, a.groups, a.group_size, a.steps, a.task,
                                                                    Path(t))
                for name, row in cache.items():
                    c, r = row["cached"], row["rebuild"]
                    print(f"  {name}, temperature 0.7: frames cached {c['time_step_s']:.1f}s vs rebuilt "
                          f"{r['time_step_s']:.1f}s: {row['speedup_step']:.2f}x; same rewards: {row['same_rewards']}")
            if "decode" in sections:
                dec = res["decode"] = decode_comparison(init, a.episodes, a.task, a.device)
                for kind in ("greedy", "sampled"):
                    d = dec[kind]
                    print(f"decode {kind}, {dec['requests']} requests: same tokens {d['same_tokens']}/{d['of']}, "
                          f"max logprob diff {d['max_logprob_diff']:.1e}; host loop {d['host_loop_s']:.3f}s, "
                          f"graph {d['graph_s']:.3f}s ({d['speedup']:.1f}x)")
            if "frames" in sections:
                fr = res["shared_frames"] = shared_frames_comparison(init, a.groups, a.group_size, a.steps, a.task,
                                                                     Path(t))
                e, sh = fr["each_drawn"], fr["shared"]
                print(f"shared frames ({sh['frames_drawn_per_step']:.0f} of {sh['frames_per_step']:.0f} frames a step "
                      f"drawn): a step {e['time_step_s']:.2f}s -> "
                      f"{sh['time_step_s']:.2f}s ({fr['speedup_step']:.2f}x; env {fr['speedup_env']:.2f}x, generate "
                      f"{fr['speedup_generate']:.2f}x); same rewards: {fr['same_rewards']}")
            if "driver" in sections:
                drv = res["driver"] = driver_comparison(init, a.episodes, a.task)
                print(f"driver, {a.episodes} sampled episodes: batched {drv['batched']['wall_s']:.1f}s vs one call "
                      f"per episode {drv['per_episode']['wall_s']:.1f}s: {drv['speedup']:.1f}x; same outcomes: "
                      f"{drv['same_outcomes']}")
        finally:  # the reference worktree goes with the temporary folder
            for tree in Path(t).glob("ref-*"):
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
                               capture_output=True)
    if "downsample" in sections:
        pool = res["downsample"] = downsample_comparison()
        print(f"frame pooling 256->64: {pool['plain']['ms_per_frame']:.2f} ms -> {pool['strided']['ms_per_frame']:.2f}"
              f" ms ({pool['speedup']:.1f}x), same pixels: {pool['same']}")
    if a.json:
        p = Path(a.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {p}")


if __name__ == "__main__":
    main()
