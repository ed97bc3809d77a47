"""Behaviour cloning of the embedded VLA on scripted-expert demonstrations of a goal suite (``robosteer vla bc``):
MemTable-Goal by default, MetaWorld tasks with ``--suite metaworld`` (:mod:`robosteer.envs.suites`).

Demonstrations come from the expert on *training* states only (the suite's ``train_start`` on; failed
demonstrations are dropped). The model learns each action token by cross-entropy over the 256 action ids, teacher-forced, as
OpenVLA is fine-tuned. The budget (demonstrations and steps) is chosen so the frozen policy leaves room for
steering, as OpenVLA does on LIBERO-Goal: see docs/results/vla.md for the per-task table it gives.

The folder written is a complete policy: ``config.json`` + ``model.safetensors`` (Hugging Face layout), the
tokenizer, ``action_stats.json`` (q01 / q99 of the demonstrations), ``suite.json``, ``bc_config.json`` and the evaluation
on the 50 evaluation states per task (``eval.json``, ``tasks.md``).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from robosteer.errors import RobosteerError
from robosteer.vla.action_tokenizer import ActionStats
from robosteer.vla.config import BCConfig
from robosteer.vla.policy import TinyVLASpec, VLAPolicy, build_tiny_vla
from robosteer.vla.rollout import run_expert
from robosteer.envs.suites import MEMTABLE, Suite


@dataclass
class Demos:
    frames: np.ndarray  # uint8 [R, H, W, 3]
    task: np.ndarray  # [R] task ids
    actions: np.ndarray  # [R, 3] raw expert actions
    scene: np.ndarray  # [R, P, 2] object and gripper positions (the env's ``scene``)
    episodes: int
    expert_success: float


def collect_demos(demos_per_task: int, tasks: list[int] | None = None, start: int | None = None,
                  suite: Suite = MEMTABLE, progress: bool = False) -> Demos:
    """Expert demonstrations on training states ``start, start + 1, ...`` (default: the suite's first training
    state) of every task (successes only)."""
    tasks = list(range(len(suite.task_names))) if tasks is None else tasks
    start = suite.train_start if start is None else start
    frames, task, actions, scene = [], [], [], []
    kept = total = 0
    bar = None
    if progress:
        from robosteer.progress import Bar

        bar = Bar(len(tasks) * demos_per_task, "expert demos", "ep")
    for t in tasks:
        states = list(range(start, start + demos_per_task))
        ep = None
        for lo in range(0, len(states), suite.batch):
            chunk = states[lo: lo + suite.batch]
            env = suite.make_env([t] * len(chunk), chunk)
            try:
                part = run_expert(env, suite.expert(env))
            finally:
                env.close()
            ep = part if ep is None else _join(ep, part)
            if bar is not None:
                bar.update(len(chunk))
        rows = np.array(ep.row_episode)
        keep = ep.success[rows]
        frames.append(np.stack(ep.frames)[keep])
        actions.append(np.stack(ep.actions)[keep])
        scene.append(np.stack(ep.scene)[keep])
        task.append(np.full(int(keep.sum()), t))
        kept += int(ep.success.sum())
        total += len(states)
    if bar is not None:
        bar.close()
    return Demos(np.concatenate(frames), np.concatenate(task), np.concatenate(actions), np.concatenate(scene), kept,
                 kept / max(total, 1))


def _join(a: Any, b: Any) -> Any:
    """Two expert runs as one (``b``'s episodes numbered after ``a``'s)."""
    n = len(a.success)
    a.frames += b.frames
    a.actions += b.actions
    a.scene += b.scene
    a.row_episode += [n + e for e in b.row_episode]
    a.success = np.concatenate([a.success, b.success])
    a.steps = np.concatenate([a.steps, b.steps])
    return a


def demo_stats(actions: np.ndarray) -> ActionStats:
    """q01 / q99 of the movement dimensions; the gripper (stored as OpenVLA's [0, 1]) is left as is."""
    a = np.array(actions, dtype=np.float64, copy=True)
    a[:, -1] = (a[:, -1] > 0).astype(np.float64)
    mask = [True] * (a.shape[1] - 1) + [False]
    stats = ActionStats.from_actions(a, mask)
    stats.q01[-1], stats.q99[-1] = 0.0, 1.0
    return stats


def random_shift(pixels: torch.Tensor, pad: int, rng: np.random.Generator,
                 points: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Each image translated by up to ``pad`` pixels each way (edge pixels repeated), as "Image Augmentation
    Is All You Need" (DrQ, section 3.1) augments: the expert's action depends on where the gripper is relative
    to its target, which a translation keeps, so the model cannot memorise absolute layouts instead.
    ``points`` ``[B, P, 2]`` (y, x in [-1, 1]) are moved with their image."""
    if pad <= 0:
        return pixels, points
    size = pixels.shape[-1]
    padded = torch.nn.functional.pad(pixels, (pad,) * 4, mode="replicate")
    out = torch.empty_like(pixels)
    shifts = rng.integers(0, 2 * pad + 1, size=(pixels.shape[0], 2))
    for i, (dy, dx) in enumerate(shifts):
        out[i] = padded[i, :, dy:dy + size, dx:dx + size]
    if points is not None:  # the crop at (dy, dx) moves the content by (pad - dy, pad - dx) pixels
        moved = torch.from_numpy((pad - shifts) * 2.0 / (size - 1)).to(points.dtype)
        points = points + moved[:, None, :]
    return out, points


VAL_DEMOS_PER_TASK = 3


@torch.no_grad()
def heldout_nll(policy: VLAPolicy, demos_per_task: int = VAL_DEMOS_PER_TASK, batch: int = 256,
                tasks: list[int] | None = None, suite: Suite = MEMTABLE) -> list[float]:
    """Mean negative log-likelihood (nats) of each action dimension's expert token on demonstrations from
    training states the BC data never uses (the suite's ``val_start`` on). Ignoring the image gives about the
    tokens' marginal entropy."""
    val = collect_demos(demos_per_task, tasks, start=suite.val_start, suite=suite)
    tokens = torch.from_numpy(policy.action_tokens(val.actions))
    total = torch.zeros(policy.action_dim, dtype=torch.float64)
    for lo in range(0, len(tokens), batch):
        rows = np.arange(lo, min(lo + batch, len(tokens)))
        b = policy.encode(val.frames[rows], [suite.instructions[t] for t in val.task[rows]])
        total -= policy.logprobs(b, tokens[rows]).double().sum(0)
    return (total / len(tokens)).tolist()


def train_bc(cfg: BCConfig, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Collect demonstrations, train the tiny VLA, save it to ``out`` and evaluate it on the evaluation states."""
    out = Path(out)
    if (out / "config.json").exists():
        raise RobosteerError(f"{out} already holds a policy; choose a new --out")
    suite = cfg.make_suite()
    if cfg.demos_per_task > suite.val_start - suite.train_start:
        raise RobosteerError(f"bc demos_per_task must be <= {suite.val_start - suite.train_start} on {suite.name} "
                             f"(the held-out states start after them), got {cfg.demos_per_task}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.time()
    tasks = suite.parse_tasks(cfg.tasks)
    demos = collect_demos(cfg.demos_per_task, tasks, suite=suite, progress=progress)
    points = suite.scene_points
    supervise = bool(cfg.keypoints and cfg.keypoint_weight)
    spec = TinyVLASpec(cfg.hidden, cfg.layers, cfg.heads, cfg.image_size, cfg.patch_size, keypoints=cfg.keypoints,
                       keypoint_anchor=points - 1 if supervise and cfg.egocentric else -1,
                       init_range=cfg.init_range, action_dim=suite.action_dim)
    model, tok = build_tiny_vla(list(suite.instructions), spec, cfg.seed)
    policy = VLAPolicy(model, tok, demo_stats(demos.actions))
    for p in model.parameters():  # the policy freezes its model; behaviour cloning is what trains it
        p.requires_grad_(True)
    tokens = torch.from_numpy(policy.action_tokens(demos.actions))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / 50) * max(0.0, 1 - s / cfg.steps) + 1e-3)
    rng = np.random.default_rng(cfg.seed)
    instructions = list(suite.instructions)
    losses = []
    bar = None
    if progress:
        from robosteer.progress import Bar

        bar = Bar(cfg.steps, "vla bc", "step")
    model.train()
    for step in range(cfg.steps):
        rows = rng.integers(0, len(tokens), size=cfg.batch)
        batch = policy.encode(demos.frames[rows], [instructions[t] for t in demos.task[rows]])
        scene = torch.from_numpy(demos.scene[rows])
        batch.pixel_values, scene = random_shift(batch.pixel_values, cfg.shift_px, rng, scene)
        loss = -policy.logprobs(batch, tokens[rows]).mean()
        if supervise:
            kp = model.vision_backbone.keypoints(batch.pixel_values)[:, :points, :2]
            loss = loss + cfg.keypoint_weight * ((kp - scene) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if bar is not None:
            bar.update(1)
            if step % 50 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}")
    if bar is not None:
        bar.close()
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    policy.save(out)
    suite.save(out)
    train_s = time.time() - t0
    info = {"demos": demos.episodes, "expert_success": demos.expert_success, "rows": int(len(tokens)),
            "final_loss": float(np.mean(losses[-50:])), "train_seconds": train_s,
            "heldout_nll_per_dim": heldout_nll(policy, VAL_DEMOS_PER_TASK, tasks=tasks, suite=suite),
            "parameters": int(sum(p.numel() for p in model.parameters()))}
    (out / "bc_config.json").write_text(json.dumps({**asdict(cfg), **info}, indent=2) + "\n")
    if cfg.eval_trials:
        from robosteer.vla.evaluate import evaluate_policy, task_table, write_eval

        res = evaluate_policy(policy, tasks, list(range(suite.n_eval_states)), cfg.eval_trials,
                              progress=progress, suite=suite)
        res["policy"] = str(out)
        write_eval(res, out / "eval.json")
        (out / "tasks.md").write_text(task_table(res))
        info["eval"] = {"rate": res["rate"], "ci95": res["ci95"],
                        "per_task": {r["task"]: r["rate"] for r in res["tasks"]}}
    return info


__all__ = ["BCConfig", "Demos", "collect_demos", "demo_stats", "random_shift", "train_bc"]
