"""Supervised fine-tuning of a planner on oracle rows, resumable.

The run folder is :mod:`robosteer.runs`'s (``config.json`` holds the SFTConfig; ``metrics.jsonl`` the
``train/`` and ``eval/`` metrics).

Batch order is a pure function of ``(seed, step)`` and the model has no dropout, so a killed run resumed from
its last checkpoint continues exactly as if it had not stopped.

Under torchrun (``--devices N``) each rank takes its share of every step's rows (:mod:`robosteer.dist`); the
loss is divided by the tokens of the whole batch, so the summed gradients are the one-process gradients.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from robosteer import dist
from robosteer.errors import RobosteerError
from robosteer.eval.diagnostics import coord_error, coordinate_spread, jaccard
from robosteer.planners.contract import parse_output
from robosteer.planners.tiny import TinyPlanner
from robosteer.runs import (MetricsLogger, check_resume, due, open_run, read_config, resolve_device,
                            restore_train_state, save_checkpoint, step_range, write_config)
from robosteer.sft.config import SFTConfig
from robosteer.sft.dataset import SFTSplit, load_dataset


def new_planner(cfg: SFTConfig) -> Any:
    """A fresh planner of ``cfg.planner`` (tiny weights, or the hf checkpoint with a new LoRA adapter)."""
    if cfg.planner == "hf":
        from robosteer.planners.hf import HFConfig, HFPlanner

        return HFPlanner(HFConfig.from_dict(cfg.hf))
    return TinyPlanner(cfg.tiny)


def _lr(cfg: SFTConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    frac = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))


def batch_indices(n_rows: int, batch: int, seed: int, step: int) -> np.ndarray:
    """Rows of optimizer step ``step``: epochs are seeded permutations, consumed in order."""
    per_epoch = max(1, n_rows // batch)
    epoch, k = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(n_rows)
    return perm[k * batch : (k + 1) * batch]


def balanced_indices(tasks: np.ndarray, batch: int, seed: int, step: int) -> np.ndarray:
    """Like :func:`batch_indices`, but each epoch holds the same number of rows of every task (drawn with
    replacement where a task has fewer), so a task with many decisions per episode does not dominate."""
    n_rows = len(tasks)
    per_epoch = max(1, n_rows // batch)
    epoch, k = divmod(step, per_epoch)
    rng = np.random.default_rng([seed, epoch, 1])
    names = sorted(set(tasks.tolist()))
    m = n_rows // len(names)
    parts = [rng.choice(np.flatnonzero(tasks == t), size=m, replace=bool((tasks == t).sum() < m)) for t in names]
    perm = rng.permutation(np.concatenate(parts))
    return perm[k * batch : (k + 1) * batch]


def sft_loss(planner: Any, split: SFTSplit, idx: np.ndarray) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean token cross-entropy of rows ``idx``. Under torchrun ``idx`` is this rank's share of the batch and
    the mean is over the tokens of every rank's share (the metrics too), so the ranks' gradients add up to the
    whole batch's."""
    rows = [split.rows[i] for i in idx]
    reqs = [split.request(r) for r in rows]
    seqs = [planner.completion_ids(r.target) for r in rows]
    st = planner.token_stats(reqs, seqs)
    logits, tgt, mask = st["logits"], st["targets"], st["mask"]
    loss = F.cross_entropy(logits.flatten(0, 1), tgt.flatten().clamp(min=0), reduction="none")
    total = (loss * mask.flatten()).sum()
    right = ((logits.argmax(-1) == tgt).float() * mask).sum()
    tokens, total_all, right_all = dist.sum_([float(mask.sum()), float(total.detach()), float(right)])
    return total / tokens, {"loss": total_all / tokens, "token_acc": right_all / tokens}


@torch.no_grad()
def evaluate_rows(planner: Any, split: SFTSplit, n: int, batch: int = 64) -> dict[str, float]:
    """Greedy decode on the first ``n`` rows: validity, coordinate error (Qwen units), keyframe Jaccard. Under
    torchrun each rank decodes its share of the rows and every rank returns the whole set's figures."""
    rows = split.rows[: n or len(split.rows)]
    mine = [rows[i] for i in dist.world().shard(len(rows))]
    local = []  # per row: None (valid) or the invalid kind, and for valid rows (xy, err, jaccard, empty, exact)
    for lo in range(0, len(mine), batch):
        chunk = mine[lo : lo + batch]
        outs = planner.generate([split.request(r) for r in chunk])
        for r, c in zip(chunk, outs):
            p = parse_output(c.text, len(r.window))
            if not p.valid:
                local.append((p.kind, None))
                continue
            xy = (p.subgoal.a, p.subgoal.b)
            local.append((None, (xy, coord_error(xy, tuple(r.qwen_xy)), jaccard(p.positions, r.positions),
                                 not p.positions, c.text == r.target)))
    per_row = dist.gather_shards(local, len(rows))
    kinds: dict[str, int] = {}
    for kind, _ in per_row:
        if kind is not None:
            kinds[kind] = kinds.get(kind, 0) + 1
    ok = [v for kind, v in per_row if kind is None]
    errs, jac = [v[1] for v in ok], [v[2] for v in ok]
    m = len(rows)
    spread = coordinate_spread([v[0] for v in ok])
    return {
        "valid_rate": len(ok) / m if m else 0.0,
        "coord_err_qwen": float(np.mean(errs)) if errs else float("nan"),
        "coord_err_px": float(np.mean(errs)) * 0.256 if errs else float("nan"),
        "keyframe_jaccard": float(np.mean(jac)) if jac else float("nan"),
        "empty_selections": sum(v[3] for v in ok),
        "exact_match": sum(v[4] for v in ok) / m if m else 0.0,
        "coord_std_x": spread["std_x"], "coord_std_y": spread["std_y"], "coord_collapsed": spread["collapsed"],
        **{f"invalid_{k}": v for k, v in kinds.items()},
    }


def train_sft(cfg: SFTConfig, out: str | Path, resume: bool = False,
              progress: Callable[[int, dict], None] | None = None, stop_after: int | None = None) -> dict[str, Any]:
    """Train (or resume) a tiny or hf planner. ``stop_after``: return after this many steps of this call (tests)."""
    run = Path(out)
    device = resolve_device(cfg.device)
    world = dist.init(device)
    open_run(run, resume, dist.threads(cfg.threads))
    dist.need(cfg.batch_size, "rows per step (--batch-size)")
    dist.agree(cfg)
    ds = load_dataset(cfg.data)
    if cfg.planner == "tiny" and not cfg.init and cfg.tiny.image_size != ds.manifest["image_size"]:
        raise RobosteerError(f"dataset frames are {ds.manifest['image_size']}px but the planner takes "
                             f"{cfg.tiny.image_size}px")
    train = ds.train
    if cfg.max_rows:  # the first episodes of every task (rows sorted by seed, stable), not the first task only
        train = SFTSplit(sorted(ds.train.rows, key=lambda r: r.seed)[: cfg.max_rows], ds.train.frames)
    if len(train) < cfg.batch_size:
        raise RobosteerError(f"{len(train)} training rows is fewer than one batch of {cfg.batch_size}")
    task_of_row = np.array([r.task for r in train.rows])
    start = 0
    if resume:
        check_resume(run, SFTConfig.from_dict(read_config(run)), cfg)
        ckpt = (run / "last").resolve()
        from robosteer.planners.base import load_planner

        planner = load_planner(str(ckpt)).to(device)
        opt = torch.optim.AdamW(planner.trainable_parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        start, _ = restore_train_state(run, opt)
    else:
        if cfg.init:
            from robosteer.planners.base import load_planner, require_trainable

            planner = require_trainable(load_planner(cfg.init), cfg.init).to(device)
            if isinstance(planner, TinyPlanner):
                cfg.planner, cfg.tiny = "tiny", planner.cfg
            else:
                cfg.planner, cfg.hf = "hf", asdict(planner.cfg)
        else:
            planner = new_planner(cfg).to(device)
        run.mkdir(parents=True, exist_ok=True)
        opt = torch.optim.AdamW(planner.trainable_parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    write_config(run, cfg, device)
    logger = MetricsLogger(run)
    planner.model.train()
    t0 = time.perf_counter()
    last: dict[str, Any] = {}
    try:
        for step in step_range(start, cfg.steps, stop_after):
            for g in opt.param_groups:
                g["lr"] = _lr(cfg, step)
            idx = (balanced_indices(task_of_row, cfg.batch_size, cfg.seed, step) if cfg.balance_tasks
                   else batch_indices(len(train), cfg.batch_size, cfg.seed, step))
            t_step = time.perf_counter()
            loss, m = sft_loss(planner, train, idx[world.shard(len(idx))])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            dist.sync_grads(planner.trainable_parameters())
            gn = torch.nn.utils.clip_grad_norm_(planner.trainable_parameters(), cfg.grad_clip)
            opt.step()
            done = step + 1
            last = {"train/loss": m["loss"], "train/token_acc": m["token_acc"], "train/grad_norm": float(gn),
                    "train/lr": _lr(cfg, step), "time/step_s": time.perf_counter() - t_step,
                    "train/rows_per_s": cfg.batch_size * (done - start) / max(1e-9, time.perf_counter() - t0)}
            if due(done, cfg.eval_every, cfg.steps):
                ev = evaluate_rows(planner, ds.val, cfg.eval_rows)
                planner.model.train()
                last.update({f"eval/{k}": v for k, v in ev.items()})
            logger.log(done, last)
            if due(done, cfg.save_every, cfg.steps):
                save_checkpoint(run, planner, opt, done)
            if progress and world.main:
                progress(done, last)
    finally:
        logger.close()
    done = start + len(step_range(start, cfg.steps, stop_after))
    return {"run": str(run), "step": done, "wall_s": time.perf_counter() - t0, "device": str(device), **last}
