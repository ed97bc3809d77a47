"""RL recipes from one warm start, side by side, each compared with the warm start on the same held-out seeds.

Each recipe is a set of ``RLConfig`` overrides on a base preset (``--preset``, default ``gpu``). The recipes
train at the same time in child processes (a tiny planner leaves a GPU mostly idle, so several share one), each
with ``--procs`` env worker processes; then every trained planner and the warm start are evaluated greedily on
the same ``--episodes`` seeds of ``--split`` and each recipe is paired with the warm start (exact McNemar).

Usage:
  python benchmarks/rl_recipes.py --init ckpt:runs/sft/checkpoints/002000 --out runs/recipes \\
      --recipe base= --recipe lr3e-5=lr=3e-5 --recipe unfrozen=freeze=none,seed=1 \\
      [--preset gpu] [--steps 40] [--episodes 1000] [--split val] [--procs 3] [--json benchmarks/results/X.json]

A recipe is ``NAME=KEY=VALUE,KEY=VALUE`` (RLConfig fields; an empty list is the preset as it is). The same row
by hand: ``robosteer train --preset P --init I --out R [--KEY VALUE ...]``, ``robosteer eval --planner
ckpt:R/last --split S --episodes N --json R.json`` and ``robosteer compare R.json WARM.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, fields
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

_CHILD = """
import json, sys, time
from robosteer.rl.config import RLConfig
from robosteer.rl.trainer import train_rl
a = json.loads(sys.argv[1])
t0 = time.perf_counter()
res = train_rl(RLConfig(**a["cfg"]), a["out"])
print("RESULT " + json.dumps({"wall_s": time.perf_counter() - t0, "step": res["step"]}))
"""


def _value(text: str, like: object) -> object:
    if isinstance(like, bool):
        return text.lower() in ("1", "true", "yes")
    if isinstance(like, int):
        return int(text)
    if isinstance(like, float):
        return float(text)
    return text


def parse_recipe(spec: str, base: object) -> tuple[str, dict]:
    name, _, body = spec.partition("=")
    names = {f.name for f in fields(base)}
    over = {}
    for item in filter(None, body.split(",")):
        k, _, v = item.partition("=")
        k = k.replace("-", "_")
        if k not in names:
            raise SystemExit(f"recipe {name}: unknown RLConfig field {k!r}")
        over[k] = _value(v, getattr(base, k))
    return name, over


def evaluate(planner: str, seeds: list[int], split: str, device: str, procs: int, path: Path) -> dict:
    from robosteer.eval.evaluator import EvalSpec, evaluate as run_eval, write_json
    from robosteer.planners import make_planner
    from robosteer.rollout import RolloutConfig

    if path.exists():
        return json.loads(path.read_text())
    pl = make_planner(planner)
    if hasattr(pl, "to"):
        pl.to(device)
    t0 = time.perf_counter()
    res = run_eval(EvalSpec("ButtonUnmaskSwap", planner, seeds, split, None, 256), pl, RolloutConfig(procs=procs))
    res["eval_s"] = time.perf_counter() - t0
    res["outcomes"] = {str(r["seed"]): bool(r["success"]) for r in res.pop("per_episode")}
    write_json(path, res)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--init", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--recipe", action="append", required=True)
    ap.add_argument("--preset", default="gpu")
    ap.add_argument("--steps", type=int, default=0, help="override every recipe's steps (0: the preset's)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--split", default="val")
    ap.add_argument("--procs", type=int, default=3, help="env worker processes per recipe")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from robosteer.envs.registry import split_seeds
    from robosteer.eval.stats import paired
    from robosteer.rl.config import rl_preset

    base = rl_preset(a.preset)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    recipes = dict(parse_recipe(r, base) for r in a.recipe)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")])}
    procs = {}
    t0 = time.perf_counter()
    for name, over in recipes.items():
        cfg = {**asdict(base), "init": a.init, "device": a.device, "procs": a.procs, "eval_every": 0, **over}
        if a.steps:
            cfg["steps"] = a.steps
        run = out / name
        if (run / "last").exists():
            continue
        log = open(out / f"{name}.log", "w")
        procs[name] = (subprocess.Popen([sys.executable, "-c", _CHILD, json.dumps({"cfg": cfg, "out": str(run)})],
                                        env=env, stdout=log, stderr=subprocess.STDOUT), cfg)
    seeds = split_seeds(a.split, a.episodes)
    warm = evaluate(a.init, seeds, a.split, a.device, a.procs, out / "warm.json")  # while the recipes train
    train_s = {}
    for name, (p, _) in procs.items():
        p.wait()
        train_s[name] = time.perf_counter() - t0
        if p.returncode != 0:
            print(f"{name}: training failed (see {out / (name + '.log')})", flush=True)
    rows = {}
    for name, over in recipes.items():
        run = out / name
        if not (run / "last").exists():
            continue
        res = evaluate(f"ckpt:{run / 'last'}", seeds, a.split, a.device, a.procs, out / f"{name}.json")
        ms = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
        ms = [m for m in ms if "reward_mean" in m]
        pr = paired(res["outcomes"], warm["outcomes"])
        rows[name] = {"overrides": over, "success": res["success_rate_all"], "warm_start": warm["success_rate_all"],
                      "paired": pr, "steps": len(ms), "episodes_drawn": sum(len(m["rewards"]) for m in ms),
                      "train_reward_first": ms[0]["reward_mean"] if ms else None,
                      "train_reward_last": ms[-1]["reward_mean"] if ms else None,
                      "train_wall_s": train_s.get(name)}
        print(f"{name:14s} {res['success_rate_all']:.3f} vs warm {warm['success_rate_all']:.3f}: "
              f"+{pr['only_a']} -{pr['only_b']} p={pr['p_mcnemar']:.3g} ({len(ms)} steps, "
              f"reward {rows[name]['train_reward_first']:.3f} -> {rows[name]['train_reward_last']:.3f})", flush=True)
    res = {"benchmark": "rl_recipes", "init": a.init, "preset": a.preset, "split": a.split, "episodes": a.episodes,
           "warm_start": {"success": warm["success_rate_all"], "eval_s": warm.get("eval_s")}, "recipes": rows,
           "wall_s": time.perf_counter() - t0,
           "command": "python benchmarks/rl_recipes.py " + " ".join(sys.argv[1:])}
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
