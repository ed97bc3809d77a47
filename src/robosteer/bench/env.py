"""MemTable stepping throughput, on one core, with the baselines measured in the same run.

Measures env-steps/s of the full subgoal-level pipeline (oracle planner, lock-step driver, grounded actor,
world stepping, and lazy 256x256 rendering of every frame a planner consumes, one every 5th step):

* ``vectorized``: 64 episodes stepped together (the target: >= 20,000 env-steps/s on one core);
* ``single``: one episode at a time, same code (the baseline the ratio is taken against);
* ``per_task`` / ``suite``: every task with 64 episodes, and all of them pooled (target >= 15,000 env-steps/s);
* ``maniskill``: ManiSkill3 PickCube-v1 on the CPU with a 128x128 camera, when the ``sims`` extra is installed;
* ``simulators``: MetaWorld button-press-v3 and LIBERO-Goal with and without frames, and robosteer's ManiSkill3
  Permanence scene with the 256x256 camera every 5th step and without, beside MemTable in the same run;
* ``maniskill_procs``: oracle episodes of ``maniskill/ButtonUnmask`` (the camera every 5th step) in this process
  against the same episodes in ``--procs`` env worker processes (one scene each; the run is unpinned for it, and
  the worker count defaults to the cores available): env steps/s and the ratio, same outcomes checked.

Usage: robosteer bench env [--json benchmarks/results/env.json] [--seconds 5] [--episodes 64]
(or python -m robosteer.bench.env, or python benchmarks/bench_env.py from a checkout)
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

TARGET = 20_000.0
SUITE_TARGET = 15_000.0  # every task of the 16, 64 episodes each, pooled


def pin_one_core() -> int | None:
    try:
        cpu = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {cpu})
        return cpu
    except (AttributeError, OSError):
        return None


def measure_memtable(task: str, batch: int, seconds: float) -> dict:
    from robosteer.planners import make_planner
    from robosteer.rollout import RolloutStats, rollout

    planner = make_planner("oracle")
    stats = RolloutStats()
    seed, episodes = 0, 0
    rollout(task, list(range(10_000_000 - batch, 10_000_000)), planner)  # warm-up (imports, sprite cache)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        res = rollout(task, list(range(seed, seed + batch)), planner, stats=stats)
        seed += batch
        episodes += len(res)
    wall = time.perf_counter() - t0
    return {
        "task": task,
        "batch": batch,
        "episodes": episodes,
        "env_steps": stats.env_steps,
        "wall_s": wall,
        "env_steps_per_s": stats.env_steps / wall,
        "episodes_per_s": episodes / wall,
        "planner_calls": stats.planner_calls,
        "frames_rendered": stats.frames_rendered,  # 256x256 planner frames (every 5th step) and initial frames
    }


def measure_maniskill(seconds: float) -> dict:
    try:
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401
    except Exception as e:  # not installed, or no Vulkan device
        return {"skipped": f"mani_skill unavailable: {type(e).__name__}: {str(e)[:160]}"}
    try:
        env = gym.make("PickCube-v1", obs_mode="rgb", num_envs=1, sim_backend="physx_cpu", render_backend="cpu",
                       sensor_configs=dict(width=128, height=128))
        env.reset(seed=0)
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            steps += 1
            if bool(term.any()) or bool(trunc.any()):  # torch tensors [num_envs]
                env.reset()
        wall = time.perf_counter() - t0
        env.close()
        return {"env": "PickCube-v1", "camera": "128x128", "env_steps": steps, "wall_s": wall,
                "env_steps_per_s": steps / wall}
    except Exception as e:
        return {"skipped": f"ManiSkill3 failed: {type(e).__name__}: {str(e)[:160]}"}


def measure_metaworld(seconds: float, render: bool) -> dict:
    """MetaWorld button-press-v3, random actions, with a 128x128 upright frame every step or none."""
    try:
        from robosteer.envs.metaworld import MetaWorldEnv

        env = MetaWorldEnv("button-press-v3", "corner", 128, render=render)
        rng = np.random.default_rng(0)
        env.reset(0)
        steps, seed = 0, 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 4))
            steps += 1
            if term or trunc:
                seed += 1
                env.reset(seed)
        wall = time.perf_counter() - t0
        env.close()
        return {"env": "button-press-v3", "frames": "128x128 every step" if render else "none",
                "env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall}
    except Exception as e:
        return {"skipped": f"MetaWorld failed: {type(e).__name__}: {str(e)[:160]}"}


def measure_libero(seconds: float, frames: bool) -> dict:
    """LIBERO-Goal task 0 from init state 0, the arm holding still, with its two 128x128 cameras or none."""
    try:
        from robosteer.envs.libero import DUMMY_ACTION, LiberoEnv

        env = LiberoEnv("libero_goal", 0, 128, frames=frames)
        env.reset(0)
        steps = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            env.step(DUMMY_ACTION)
            steps += 1
        wall = time.perf_counter() - t0
        env.close()
        return {"env": "libero_goal task 0", "frames": "2 cameras 128x128" if frames else "none",
                "env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall}
    except Exception as e:
        return {"skipped": f"LIBERO failed: {type(e).__name__}: {str(e)[:160]}"}


def measure_maniskill_permanence(seconds: float, every: int) -> dict:
    """robosteer's ManiSkill3 Permanence scene (maniskill/ButtonUnmaskSwap), the arm holding still, with the
    256x256 front camera (RGB + positions + segmentation) captured every ``every`` steps (0: never)."""
    try:
        from robosteer.envs.maniskill.vec_env import AdapterVecEnv

        env = AdapterVecEnv("maniskill/ButtonUnmaskSwap")
        env.reset([20260601])
        ep = env.eps[0]
        steps = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            env.adapter.before_control(ep)
            ep.env.step(env.torch.tensor(np.concatenate([ep.target - ep.base, ep.rotvec, [1.0]])[None],
                                         dtype=env.torch.float32))
            steps += 1
            if every and steps % every == 0:
                env._camera(ep)
        wall = time.perf_counter() - t0
        return {"env": "maniskill/ButtonUnmaskSwap", "frames": f"256x256 every {every} steps" if every else "none",
                "env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall}
    except Exception as e:
        return {"skipped": f"ManiSkill3 failed: {type(e).__name__}: {str(e)[:160]}"}


def measure_maniskill_procs(procs: int, episodes: int) -> dict:
    """The same ManiSkill3 oracle episodes here and in ``procs`` env worker processes (one scene each)."""
    try:
        from robosteer.planners import make_planner
        from robosteer.rollout import RolloutConfig, RolloutStats, rollout

        seeds = list(range(20260601, 20260601 + episodes))
        out = {"env": "maniskill/ButtonUnmask", "episodes": episodes, "workers": procs,
               "frames": "256x256 every 5 steps"}
        results = {}
        for name, n in (("local", 0), ("procs", procs)):
            # warm-up on validation seeds: imports, the worker processes, their scenes
            rollout("maniskill/ButtonUnmask", list(range(10_000_000, 10_000_000 + episodes)), make_planner("oracle"),
                    RolloutConfig(procs=n))
            stats = RolloutStats()
            t0 = time.perf_counter()
            res = rollout("maniskill/ButtonUnmask", seeds, make_planner("oracle"), RolloutConfig(procs=n), stats=stats)
            wall = time.perf_counter() - t0
            results[name] = [(r.success, r.steps) for r in res]
            steps = sum(r.steps for r in res)
            out[name] = {"env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall,
                         "successes": sum(r.success for r in res)}
        out["speedup"] = out["procs"]["env_steps_per_s"] / out["local"]["env_steps_per_s"]
        out["same_episodes"] = results["local"] == results["procs"]
        return out
    except Exception as e:
        return {"skipped": f"ManiSkill3 failed: {type(e).__name__}: {str(e)[:160]}"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", default="benchmarks/results/env.json")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--no-maniskill", action="store_true", help="skip ManiSkill3")
    ap.add_argument("--no-simulators", action="store_true", help="MemTable only (no ManiSkill3, MetaWorld, LIBERO)")
    ap.add_argument("--procs", type=int, default=0, help="maniskill_procs: env worker processes (0: the cores "
                    "available)")
    ap.add_argument("--procs-episodes", type=int, default=0, help="maniskill_procs: episodes (0: 2 per worker)")
    args = ap.parse_args()
    try:
        cores = sorted(os.sched_getaffinity(0))
    except AttributeError:
        cores = list(range(os.cpu_count() or 1))
    cpu = pin_one_core()
    from robosteer import __version__
    from robosteer.envs.registry import TASKS

    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        rev = ""
    main_task = "ButtonUnmaskSwap"
    vec = measure_memtable(main_task, args.episodes, args.seconds)
    single = measure_memtable(main_task, 1, args.seconds)
    from robosteer.envs.registry import get_task

    per_task = {t: measure_memtable(t, args.episodes, max(min(1.0, args.seconds), args.seconds / 2)) for t in TASKS
                if get_task(t).simulator == "memtable"}
    suite = {"tasks": len(per_task), "env_steps": sum(r["env_steps"] for r in per_task.values()),
             "wall_s": sum(r["wall_s"] for r in per_task.values())}
    suite["env_steps_per_s"] = suite["env_steps"] / suite["wall_s"]
    suite["slowest_task"] = min(per_task, key=lambda t: per_task[t]["env_steps_per_s"])
    no_ms = args.no_maniskill or args.no_simulators
    ms = {"skipped": "--no-maniskill"} if no_ms else measure_maniskill(args.seconds)
    sims = {} if args.no_simulators else {"metaworld_frames": measure_metaworld(args.seconds, True),
                                          "metaworld_state": measure_metaworld(args.seconds, False),
                                          "libero_frames": measure_libero(args.seconds, True),
                                          "libero_state": measure_libero(args.seconds, False)}
    if not no_ms:
        sims["maniskill_permanence_frames_every_5"] = measure_maniskill_permanence(args.seconds, 5)
        sims["maniskill_permanence_state"] = measure_maniskill_permanence(args.seconds, 0)
        if hasattr(os, "sched_setaffinity") and cpu is not None:
            os.sched_setaffinity(0, set(cores))  # the workers take the host's cores
        n = args.procs or len(cores)
        sims["maniskill_procs"] = measure_maniskill_procs(n, args.procs_episodes or 2 * n)
        if cpu is not None:
            pin_one_core()
    out = {
        "benchmark": "memtable_env",
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "cpu_pinned": cpu, "numpy": np.__version__, "robosteer": __version__, "git": rev},
        "vectorized": vec,
        "single": single,
        "per_task": per_task,
        "suite": suite,
        "suite_target_env_steps_per_s": SUITE_TARGET,
        "suite_meets_target": suite["env_steps_per_s"] >= SUITE_TARGET,
        "maniskill": ms,
        "simulators": sims,
        "ratios": {
            "vectorized_over_single": vec["env_steps_per_s"] / single["env_steps_per_s"],
            "vectorized_over_maniskill": (vec["env_steps_per_s"] / ms["env_steps_per_s"]
                                          if "env_steps_per_s" in ms else None),
        },
        "target_env_steps_per_s": TARGET,
        "meets_target": vec["env_steps_per_s"] >= TARGET,
    }
    p = Path(args.json)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=2) + "\n")
    print(f"MemTable {main_task}, 1 core: {vec['env_steps_per_s']:,.0f} env-steps/s with {args.episodes} episodes "
          f"(target {TARGET:,.0f}: {'met' if out['meets_target'] else 'MISSED'}); "
          f"{single['env_steps_per_s']:,.0f} with 1 (x{out['ratios']['vectorized_over_single']:.1f})")
    for t, r in per_task.items():
        print(f"  {t:18s} {r['env_steps_per_s']:>10,.0f} env-steps/s")
    print(f"all {suite['tasks']} tasks pooled: {suite['env_steps_per_s']:,.0f} env-steps/s (target "
          f"{SUITE_TARGET:,.0f}: {'met' if out['suite_meets_target'] else 'MISSED'}; slowest {suite['slowest_task']})")
    if "env_steps_per_s" in ms:
        print(f"ManiSkill3 PickCube-v1 CPU 128x128: {ms['env_steps_per_s']:,.1f} env-steps/s "
              f"(MemTable x{out['ratios']['vectorized_over_maniskill']:,.0f})")
    else:
        print(f"ManiSkill3: {ms['skipped']}")
    mp = sims.get("maniskill_procs", {})
    if "speedup" in mp:
        print(f"ManiSkill3 oracle episodes, {mp['episodes']} of maniskill/ButtonUnmask: "
              f"{mp['local']['env_steps_per_s']:,.1f} env-steps/s here, {mp['procs']['env_steps_per_s']:,.1f} in "
              f"{mp['workers']} worker processes ({mp['speedup']:.2f}x; same episodes: {mp['same_episodes']})")
    for name, r in sims.items():
        if name == "maniskill_procs":
            continue
        print(f"{name:38s} " + (f"{r['env_steps_per_s']:>10,.1f} env-steps/s (MemTable x"
                                f"{vec['env_steps_per_s'] / r['env_steps_per_s']:,.0f})" if "env_steps_per_s" in r
                                else r["skipped"]))
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
