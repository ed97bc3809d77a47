"""Training the video planner (``robosteer video train``): v-prediction on expert clips.

Per step: a batch of clips (:meth:`~robosteer.diffusion.data.Videos.clip_rows`), a timestep and noise per clip,
condition dropout (``p_uncond``: text and frame both, for classifier-free guidance), the goal token on a
``goal_token_p`` share of clips, and the loss

    w(abar_t) * |v_theta(x_t, t, c) - v|^2   +   align_weight * CE(goal image -> its instruction)

with AVDC's min-SNR-gamma weights (``snr_gamma = 5``; 0 for ``w = 1``: after the default preset's 600 steps,
uniform weights left more noise in the generated frames, measured). The second term is CLIP's objective between goal-image and instruction embeddings, so a goal embedding
appended at sampling time (eq. 4) lives in the text's space. Every random draw of step ``s`` comes from
generators seeded by ``(seed, s)``, so a resumed run repeats exactly what an uninterrupted one does.

Under torchrun (``--devices N``, :mod:`robosteer.dist`) each rank computes its share of every step's clips,
with the noise the whole batch draws, and the gradients are summed over ranks.

The run folder (``runs.py`` conventions): ``config.json``, ``videos.npz`` / ``val_videos.npz`` (the expert
videos, collected once), ``metrics.jsonl``, ``tb/``, ``checkpoints/N`` (a loadable model folder), ``last``,
and ``samples.png`` (validation clips: condition, expert, generated) at the end.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from robosteer import dist
from robosteer.diffusion.config import VideoTrainConfig
from robosteer.diffusion.data import Videos, collect_videos
from robosteer.diffusion.model import VideoPlanner, VideoSpec
from robosteer.diffusion.samplers import Cond
from robosteer.diffusion.schedule import add_noise, make_scheduler, min_snr_weight, v_target
from robosteer.errors import RobosteerError
from robosteer.runs import (MetricsLogger, check_resume, due, open_run, read_config, resolve_device,
                            restore_train_state, save_checkpoint, step_range, write_config)

VAL_SEED = 12345


def _videos(cfg: VideoTrainConfig, run: Path, suite: Any, tasks: list[int], progress: bool) -> tuple[Videos, Videos | None]:
    cams = cfg.camera_list()
    path = run / "videos.npz"
    if path.exists():
        train = Videos.load(path)
    else:
        train = collect_videos(suite, tasks, cfg.episodes_per_task, cfg.size, cams, progress=progress)
        train.save(path)
    val = None
    if cfg.val_episodes:
        vpath = run / "val_videos.npz"
        if vpath.exists():
            val = Videos.load(vpath)
        else:
            val = collect_videos(suite, tasks, cfg.val_episodes, cfg.size, cams, start=suite.val_start)
            val.save(vpath)
    return train, val


def build_model(cfg: VideoTrainConfig, suite: Any, tasks: list[int]) -> VideoPlanner:
    spec = VideoSpec(env=cfg.env, tasks=[suite.task_names[t] for t in tasks],
                     instructions=[suite.instructions[t] for t in tasks], frames=cfg.frames, size=cfg.size,
                     channels=cfg.channel_list(), layers_per_block=cfg.layers_per_block, embed_dim=cfg.embed_dim,
                     goal_encoder=cfg.goal_encoder,
                     cameras=list(cfg.camera_list()) if cfg.env == "metaworld" else [])
    torch.manual_seed(cfg.seed)
    return VideoPlanner(spec)


def batch_of(videos: Videos, rows: np.ndarray, episodes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(condition frames [B, S, S, 3], future frames [B, F, S, S, 3], goal frames [B, S, S, 3]) as uint8."""
    fr = videos.frames[rows]
    goal = videos.frames[videos.start[episodes] + videos.length[episodes] - 1]
    return fr[:, 0], fr[:, 1:], goal


def to_video(frames: np.ndarray) -> torch.Tensor:
    """uint8 [B, F, S, S, 3] -> float [B, F, 3, S, S] in [-1, 1]."""
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 1, 4, 2, 3).float() / 127.5 - 1.0


def losses(model: VideoPlanner, sched: Any, videos: Videos, episodes: np.ndarray, rows: np.ndarray,
           gen: torch.Generator, drop: np.ndarray, goal_token: np.ndarray, task_pos: np.ndarray,
           device: torch.device, snr_gamma: float = 0.0, part: list[int] | None = None) -> dict[str, torch.Tensor]:
    """The two losses of one batch (see the module docstring); ``task_pos``: each clip's index among the
    model's instructions. ``part``: the clips this rank computes (torchrun): the timesteps and noise are drawn
    for the whole batch and sliced, and the means stay over the whole batch, so the ranks' losses add up to it
    (their ``align_acc`` too)."""
    spec = model.spec
    n = len(episodes)
    t_all = torch.randint(0, spec.train_steps, (n,), generator=gen)
    shape = (n, rows.shape[1] - 1, 3, *videos.frames.shape[1:3])  # the batch's future frames [B, F, 3, S, S]
    eps_all = torch.randn(shape, generator=gen)
    if part is not None:
        episodes, rows, drop, goal_token, task_pos = (x[part] for x in (episodes, rows, drop, goal_token, task_pos))
        t_all, eps_all = t_all[part], eps_all[part]
    cond_f, future, goal = batch_of(videos, rows, episodes)
    x0 = to_video(future).to(device)
    b = x0.shape[0]
    t = t_all
    eps = eps_all.to(device)
    abar = sched.alphas_cumprod[t].to(device).view(b, 1, 1, 1, 1)
    x_t = add_noise(x0, eps, abar)
    instr = [spec.instructions[int(k)] for k in task_pos]
    text = model.text_tokens(instr)
    g_emb = model.goal_embedding(goal)
    tokens = torch.cat([text, g_emb[:, None].to(text.dtype)], 1)
    mask = torch.ones(b, 2, dtype=torch.bool)
    mask[:, 1] = torch.from_numpy(goal_token)
    cond = Cond(model.check_frames(cond_f).to(device), tokens, mask.to(device), torch.from_numpy(drop).to(device))
    v = model(x_t, t.to(device), cond)
    w = min_snr_weight(abar.flatten(), snr_gamma) if snr_gamma > 0 else torch.ones(b, device=device)
    v_loss = (w * ((v - v_target(x0, eps, abar)) ** 2).mean(dim=(1, 2, 3, 4))).sum() / n
    out = {"v": v_loss}
    if len(spec.instructions) > 1:
        all_text = model.text(spec.instructions)
        logits = model.logit_scale.exp().clamp(max=100.0) * g_emb @ all_text.T
        target = torch.from_numpy(task_pos).to(device)
        out["align"] = torch.nn.functional.cross_entropy(logits, target, reduction="sum") / n
        out["align_acc"] = (logits.argmax(1) == target).float().sum() / n
    return out


def _step_draws(cfg: VideoTrainConfig, videos: Videos, step: int, batch: int) -> tuple[Any, ...]:
    rng = np.random.default_rng([cfg.seed, step])
    episodes = rng.integers(0, videos.episodes, size=batch)
    rows = videos.clip_rows(episodes, rng, cfg.frames)
    drop = rng.random(batch) < cfg.p_uncond
    goal_token = rng.random(batch) < cfg.goal_token_p
    gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
    return episodes, rows, drop, goal_token, gen


@torch.no_grad()
def validation_loss(model: VideoPlanner, sched: Any, cfg: VideoTrainConfig, val: Videos, task_pos_of: dict[int, int],
                    device: torch.device) -> float:
    """The v-loss on held-out expert clips, with fixed clips, timesteps and noise (comparable across steps)."""
    n = min(64, max(val.episodes, 1) * 4)
    rng = np.random.default_rng(VAL_SEED)
    episodes = rng.integers(0, val.episodes, size=n)
    rows = val.clip_rows(episodes, rng, cfg.frames)
    gen = torch.Generator().manual_seed(VAL_SEED)
    pos = np.array([task_pos_of[int(val.task[e])] for e in episodes])
    model.eval()
    out = losses(model, sched, val, episodes, rows, gen, np.zeros(n, bool), np.zeros(n, bool), pos, device,
                 cfg.snr_gamma)
    model.train()
    return float(out["v"])


def _lr(cfg: VideoTrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    frac = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


def train_video(cfg: VideoTrainConfig, run: str | Path, resume: bool = False,
                progress: Callable[[int, dict], None] | None = None, stop_after: int | None = None,
                show_collect: bool = False) -> dict[str, Any]:
    """Train (or resume) the video planner in ``run``; returns ``{"step", "wall_s", "model"}``."""
    run = Path(run)
    device = resolve_device(cfg.device)
    world = dist.init(device)
    open_run(run, resume, dist.threads(cfg.threads))
    dist.need(cfg.batch, "clips per step (--batch)")
    dist.agree(cfg)
    suite = cfg.make_suite()
    tasks = suite.parse_tasks(cfg.tasks if cfg.env == "memtable" else "")
    run.mkdir(parents=True, exist_ok=True)
    if resume:
        check_resume(run, VideoTrainConfig(**read_config(run)), cfg)
    write_config(run, cfg, device)
    t0 = time.time()
    if world.main:  # rank 0 collects the expert videos once; the other ranks read its files
        train, val = _videos(cfg, run, suite, tasks, show_collect)
    dist.barrier()
    if not world.main:
        train, val = _videos(cfg, run, suite, tasks, False)
    part = world.shard(cfg.batch) if world.size > 1 else None
    task_pos_of = {t: i for i, t in enumerate(tasks)}
    if resume:
        model = VideoPlanner.load((run / "last").resolve())
    else:
        model = build_model(cfg, suite, tasks)
    model.to(device).train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.0)
    start = 0
    if resume:
        start, _ = restore_train_state(run, opt)
    sched = make_scheduler(model.spec.train_steps)
    log = MetricsLogger(run)
    step = start
    try:
        for step in step_range(start, cfg.steps, stop_after):
            ts = time.time()
            episodes, rows, drop, goal_token, gen = _step_draws(cfg, train, step, cfg.batch)
            pos = np.array([task_pos_of[int(train.task[e])] for e in episodes])
            for g in opt.param_groups:
                g["lr"] = _lr(cfg, step)
            out = losses(model, sched, train, episodes, rows, gen, drop, goal_token, pos, device, cfg.snr_gamma,
                         part)
            loss = out["v"] + cfg.align_weight * out.get("align", torch.zeros(()))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            dist.sync_grads(params)
            gn = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            done = step + 1
            names = sorted(out)
            out = dict(zip(names + ["total"], dist.sum_([float(out[k].detach()) for k in names]
                                                         + [float(loss.detach())])))
            m = {"loss/v": out["v"], "loss/total": out["total"], "train/grad_norm": float(gn),
                 "train/lr": opt.param_groups[0]["lr"], "time/step_s": time.time() - ts}
            if "align" in out:
                m["loss/align"] = out["align"]
                m["train/align_acc"] = out["align_acc"]
            eval_due = due(done, cfg.eval_every, cfg.steps) or (not cfg.eval_every and done == cfg.steps)
            if world.main and val is not None and eval_due:
                m["eval/v_loss"] = validation_loss(model, sched, cfg, val, task_pos_of, device)
            log.log(done, m)
            if due(done, cfg.save_every, cfg.steps) or done == cfg.steps:
                save_checkpoint(run, model, opt, done)
            if progress is not None and world.main:
                progress(done, m)
            step = done
    finally:
        log.close()
    if world.main and step >= cfg.steps and val is not None and not (run / "samples.png").exists():
        from robosteer.diffusion.sample import sample_sheet

        sample_sheet(model.eval(), val, task_pos_of, run / "samples.png", seed=cfg.seed)
    return {"step": step, "wall_s": time.time() - t0, "model": str((run / "last").resolve()) if (run / "last").exists()
            else None}


def config_of(run: str | Path) -> VideoTrainConfig:
    path = Path(run) / "config.json"
    if not path.exists():
        raise RobosteerError(f"no video run in {run} (no config.json)")
    return VideoTrainConfig(**read_config(Path(run)))


__all__ = ["VideoTrainConfig", "build_model", "config_of", "losses", "train_video", "validation_loss"]
