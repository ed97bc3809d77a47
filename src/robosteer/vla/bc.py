"""Behaviour cloning of the embedded VLA on scripted-expert demonstrations of MemTable-Goal (``robosteer vla bc``).

Demonstrations come from the expert on *training* states only (``TRAIN_STATES_START`` on; failed demonstrations
are dropped). The model learns each action token by cross-entropy over the 256 action ids, teacher-forced, as
OpenVLA is fine-tuned. The budget (demonstrations and steps) is chosen so the frozen policy leaves room for
steering, as OpenVLA does on LIBERO-Goal: see docs/results/vla.md for the per-task table it gives.

The folder written is a complete policy: ``config.json`` + ``model.safetensors`` (Hugging Face layout), the
tokenizer, ``action_stats.json`` (q01 / q99 of the demonstrations), ``bc_config.json`` and the evaluation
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

from robosteer.envs.memtable.goal import (GOAL_TASKS, N_EVAL_STATES, TRAIN_STATES_START, GoalEnv, GoalExpert,
                                          parse_tasks)
from robosteer.errors import RobosteerError
from robosteer.vla.action_tokenizer import ActionStats
from robosteer.vla.config import SCENE_POINTS, BCConfig
from robosteer.vla.policy import TinyVLASpec, VLAPolicy, build_tiny_vla
from robosteer.vla.rollout import run_expert


@dataclass
class Demos:
    frames: np.ndarray  # uint8 [R, H, W, 3]
    task: np.ndarray  # [R] task ids
    actions: np.ndarray  # [R, 3] raw expert actions
    scene: np.ndarray  # [R, 7, 2] object and gripper positions (GoalEnv.scene)
    episodes: int
    expert_success: float


def collect_demos(demos_per_task: int, tasks: list[int] | None = None, start: int = TRAIN_STATES_START) -> Demos:
    """Expert demonstrations on training states ``start, start + 1, ...`` of every task (successes only)."""
    tasks = list(range(len(GOAL_TASKS))) if tasks is None else tasks
    frames, task, actions, scene = [], [], [], []
    kept = total = 0
    for t in tasks:
        states = list(range(start, start + demos_per_task))
        env = GoalEnv([t] * len(states), states)
        ep = run_expert(env, GoalExpert(env))
        rows = np.array(ep.row_episode)
        keep = ep.success[rows]
        frames.append(np.stack(ep.frames)[keep])
        actions.append(np.stack(ep.actions)[keep])
        scene.append(np.stack(ep.scene)[keep])
        task.append(np.full(int(keep.sum()), t))
        kept += int(ep.success.sum())
        total += len(states)
    return Demos(np.concatenate(frames), np.concatenate(task), np.concatenate(actions), np.concatenate(scene), kept,
                 kept / max(total, 1))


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
VAL_START = TRAIN_STATES_START + 500_000  # training states no BC run draws its demonstrations from


@torch.no_grad()
def heldout_nll(policy: VLAPolicy, demos_per_task: int = VAL_DEMOS_PER_TASK, batch: int = 256,
                tasks: list[int] | None = None) -> list[float]:
    """Mean negative log-likelihood (nats) of each action dimension's expert token on demonstrations from
    training states the BC data never uses. Ignoring the image gives about the tokens' marginal entropy."""
    val = collect_demos(demos_per_task, tasks, start=VAL_START)
    tokens = torch.from_numpy(policy.action_tokens(val.actions))
    total = torch.zeros(policy.action_dim, dtype=torch.float64)
    for lo in range(0, len(tokens), batch):
        rows = np.arange(lo, min(lo + batch, len(tokens)))
        b = policy.encode(val.frames[rows], [GOAL_TASKS[t].instruction for t in val.task[rows]])
        total -= policy.logprobs(b, tokens[rows]).double().sum(0)
    return (total / len(tokens)).tolist()


def train_bc(cfg: BCConfig, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Collect demonstrations, train the tiny VLA, save it to ``out`` and evaluate it on the evaluation states."""
    out = Path(out)
    if (out / "config.json").exists():
        raise RobosteerError(f"{out} already holds a policy; choose a new --out")
    if cfg.demos_per_task > VAL_START - TRAIN_STATES_START:
        raise RobosteerError(f"bc demos_per_task must be <= {VAL_START - TRAIN_STATES_START} (the held-out states "
                             f"start after them), got {cfg.demos_per_task}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.time()
    tasks = parse_tasks(cfg.tasks)
    demos = collect_demos(cfg.demos_per_task, tasks)
    supervise = bool(cfg.keypoints and cfg.keypoint_weight)
    spec = TinyVLASpec(cfg.hidden, cfg.layers, cfg.heads, cfg.image_size, cfg.patch_size, keypoints=cfg.keypoints,
                       keypoint_anchor=SCENE_POINTS - 1 if supervise and cfg.egocentric else -1,
                       init_range=cfg.init_range)
    model, tok = build_tiny_vla([t.instruction for t in GOAL_TASKS], spec, cfg.seed)
    policy = VLAPolicy(model, tok, demo_stats(demos.actions))
    for p in model.parameters():  # the policy freezes its model; behaviour cloning is what trains it
        p.requires_grad_(True)
    tokens = torch.from_numpy(policy.action_tokens(demos.actions))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / 50) * max(0.0, 1 - s / cfg.steps) + 1e-3)
    rng = np.random.default_rng(cfg.seed)
    instructions = [GOAL_TASKS[t].instruction for t in range(len(GOAL_TASKS))]
    losses = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, desc="vla bc", unit="step", leave=False)
    model.train()
    for step in range(cfg.steps):
        rows = rng.integers(0, len(tokens), size=cfg.batch)
        batch = policy.encode(demos.frames[rows], [instructions[t] for t in demos.task[rows]])
        scene = torch.from_numpy(demos.scene[rows])
        batch.pixel_values, scene = random_shift(batch.pixel_values, cfg.shift_px, rng, scene)
        loss = -policy.logprobs(batch, tokens[rows]).mean()
        if supervise:
            kp = model.vision_backbone.keypoints(batch.pixel_values)[:, :SCENE_POINTS, :2]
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
    train_s = time.time() - t0
    info = {"demos": demos.episodes, "expert_success": demos.expert_success, "rows": int(len(tokens)),
            "final_loss": float(np.mean(losses[-50:])), "train_seconds": train_s,
            "heldout_nll_per_dim": heldout_nll(policy, VAL_DEMOS_PER_TASK, tasks=tasks),
            "parameters": int(sum(p.numel() for p in model.parameters()))}
    (out / "bc_config.json").write_text(json.dumps({**asdict(cfg), **info}, indent=2) + "\n")
    if cfg.eval_trials:
        from robosteer.vla.evaluate import evaluate_policy, task_table, write_eval

        res = evaluate_policy(policy, tasks, list(range(N_EVAL_STATES)), cfg.eval_trials,
                              progress=progress)
        res["policy"] = str(out)
        write_eval(res, out / "eval.json")
        (out / "tasks.md").write_text(task_table(res))
        info["eval"] = {"rate": res["rate"], "ci95": res["ci95"],
                        "per_task": {r["task"]: r["rate"] for r in res["tasks"]}}
    return info


__all__ = ["BCConfig", "Demos", "collect_demos", "demo_stats", "random_shift", "train_bc"]
