"""Fingerprint the demo's learned stages, to tell a code change from a machine's float arithmetic.

Builds the demo's SFT dataset (oracle episodes on the four embedded Permanence tasks), trains the default SFT
preset for a few steps, and, given a warm start, runs a few GRPO steps with the demo's settings; prints and
saves the dataset digest and the per-step losses, rewards and gradient norms. Run it with two checkouts on one
machine and one thread (same figures: the code is not the cause), or one checkout on two machines:

    PYTHONPATH=src python benchmarks/check_determinism.py --out /tmp/det-new --init ckpt:runs/demo/sft/last
    PYTHONPATH=../old/src python benchmarks/check_determinism.py --out /tmp/det-old --init ckpt:runs/demo/sft/last
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

MARK = ".check_determinism"


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(folder.rglob("*")):
        if f.is_file() and f.name != "manifest.json":  # the manifest records when it was built
            h.update(f.relative_to(folder).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _metrics(run: Path, keys: tuple[str, ...]) -> list[dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [{k: r[k] for k in ("step",) + keys if k in r} for r in rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True,
                    help="scratch folder: new, empty, or an earlier run of this check (emptied first)")
    ap.add_argument("--episodes", type=int, default=1000, help="oracle episodes per task (the demo's 1,000)")
    ap.add_argument("--sft-steps", type=int, default=30)
    ap.add_argument("--init", default="", help="warm start for the GRPO steps (ckpt:PATH); none: SFT only")
    ap.add_argument("--rl-steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    from robosteer.errors import RobosteerError

    try:
        _check(a)
    except RobosteerError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def _check(a: argparse.Namespace) -> None:
    import torch

    from robosteer.envs.registry import resolve_tasks
    from robosteer.errors import RobosteerError
    from robosteer.planners.base import load_planner
    from robosteer.sft.dataset import build_dataset
    from robosteer.sft.config import preset
    from robosteer.sft.trainer import train_sft

    if a.out.exists() and any(a.out.iterdir()) and not (a.out / MARK).exists():
        raise RobosteerError(f"--out {a.out} holds other files; give a new folder (this check empties it)")
    if a.init:
        load_planner(a.init)  # a missing or bad warm start fails now, not after the SFT steps
    torch.set_num_threads(a.threads)
    shutil.rmtree(a.out, ignore_errors=True)
    a.out.mkdir(parents=True)
    (a.out / MARK).touch()  # this folder is this check's to empty next time, even if this run stops early
    data = a.out / "sft-data"
    build_dataset(data, tuple(resolve_tasks("suite:permanence")), a.episodes, 16, swap_free=0.5)
    result: dict = {"threads": a.threads, "episodes": a.episodes, "data_sha256_16": _digest(data)}
    train_sft(preset("demo", data=str(data), steps=1250, threads=a.threads), a.out / "sft",
              stop_after=a.sft_steps)
    result["sft"] = _metrics(a.out / "sft", ("train/loss", "train/grad_norm"))[-1]
    if a.init:
        from robosteer.rl.config import RLConfig
        from robosteer.rl.trainer import train_rl

        cfg = RLConfig(algo="grpo", init=a.init, task="ButtonUnmaskSwap", memory="standard", steps=20,
                       group_size=8, groups_per_step=4, max_groups_drawn=12, temperature=1.0, freeze="none",
                       lr=1e-4, epochs=1, eval_every=0, save_every=100, threads=a.threads)  # the demo's GRPO
        train_rl(cfg, a.out / "grpo", stop_after=a.rl_steps)
        result["grpo"] = _metrics(a.out / "grpo", ("reward_mean", "loss", "grad_norm", "invalid_rate"))
    (a.out / "determinism.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
