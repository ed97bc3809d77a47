"""GRPO on a steering module of a frozen VLA with binary task reward (``robosteer vla train``).

"Lightweight Adaptation of Pretrained Robot Manipulation Systems", section 4.2.2: each step runs rollouts of
the policy with the module attached (sampled at ``temperature``), rewards each episode 1 on success and 0
otherwise, normalises the rewards within a group (eq. 6) and minimises ``-sum_i A_i log p(a_i)`` over every
action token of every episode (eq. 7, divided by the number of episodes), through the clipped surrogate of
:func:`robosteer.rl.losses.clipped_pg_loss` (with one epoch the ratio is 1 and the clip never binds).

Groups (``group_by``):

* ``batch`` (the paper's setting): one group of ``rollouts`` episodes, each from its own randomly drawn
  training state, so the group's mean mixes easy and hard states;
* ``state``: ``rollouts / per_state`` training states, ``per_state`` episodes from each, normalised within
  each state, the way GRPO groups completions by prompt for language models; the between-state variance
  the paper blames (section 4.3.2) no longer enters the advantage.

Dynamic sampling drops groups whose rewards are all equal and draws again, up to ``max_draws`` times the
rollouts per step. The suite (MemTable-Goal or MetaWorld) is the policy folder's (:func:`robosteer.envs.suites.
suite_of`). Training states are the suite's training range, never the evaluation states 0..49; a
curriculum restricts them to those whose success in a ``vla states --split train`` diagnostic is at least
``curriculum_min`` (0.6, section 4.3.4). ``bc_steps`` trains the module by behaviour cloning on expert
demonstrations first (BC warm start, section 4.3.5).

Under torchrun (``--devices N``, :mod:`robosteer.dist`) each rank runs its share of every draw's episodes and
the gradients are summed over ranks; the episodes and the update are those of one process.

Run folder (:mod:`robosteer.runs`): ``config.json``, ``metrics.jsonl``, ``checkpoints/NNNNNN`` (a module folder
+ ``train_state.pt``) and ``last``. The episodes of step ``s`` are a pure function of ``(seed, s)``, so a
resumed run ends identical to an uninterrupted one.
"""

from __future__ import annotations

import functools
import json
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from robosteer import dist
from robosteer.errors import RobosteerError
from robosteer.rl.advantages import grpo_advantages, zero_variance
from robosteer.rl.losses import clipped_pg_loss, kl_k3
from robosteer.runs import (MetricsLogger, check_resume, due, open_run, read_config, resolve_device,
                            restore_train_state, save_checkpoint, step_range, write_config)
from robosteer.vla.config import VLATrainConfig
from robosteer.vla.modules import attach, load_module, make_module, save_module
from robosteer.vla.policy import VLAPolicy
from robosteer.vla.rollout import run_policy
from robosteer.envs.suites import Suite, suite_of

# placement fields of a vla run: they may change on resume
PLACEMENT = ("steps", "threads", "device", "eval_every", "save_every", "trust_remote_code", "act_loop")


@dataclass
class Group:
    """Episodes whose rewards are normalised together, and the policy steps they took."""

    rewards: list[float]
    frames: list[np.ndarray]  # per row
    instructions: list[str]  # per row
    tokens: list[np.ndarray]  # per row [D]
    logps: list[np.ndarray]  # per row [D], at sampling time
    member: list[int]  # per row: the episode's index within the group
    states: list[int]


# ---------------------------------------------------------------------------------------------------- states
@functools.lru_cache(maxsize=8)
def _policy_suite(policy: str) -> Suite:
    return suite_of(policy or None)


def _suite(cfg: VLATrainConfig) -> Suite:
    """The policy folder's suite, read once per folder (a step draws and rolls out through it)."""
    return _policy_suite(cfg.policy)


def train_pool(cfg: VLATrainConfig) -> list[tuple[int, int]]:
    """The (task, state) pairs GRPO draws from: every training state of the tasks, or the curriculum's."""
    suite = _suite(cfg)
    tasks = suite.parse_tasks(cfg.tasks)
    if not cfg.curriculum:
        return [(t, -1) for t in tasks]  # -1: any training state, drawn uniformly
    path = Path(cfg.curriculum)
    if not path.is_file():
        raise RobosteerError(f"curriculum file {path} not found; write one with `robosteer vla states --split train`")
    diag = json.loads(path.read_text())
    t = suite.task_id(diag["task"])
    if t not in tasks:
        raise RobosteerError(f"curriculum {path} is for task {diag['task']}, not among the trained tasks")
    rows = diag["states"]
    if any(suite.is_eval_state(r["state"]) for r in rows):
        raise RobosteerError(f"curriculum {path} lists evaluation states: training on them leaks the evaluation; "
                             f"run `robosteer vla states --split train`")
    pool = [(t, int(r["state"])) for r in rows if r["rate"] >= cfg.curriculum_min]
    if not pool:
        raise RobosteerError(f"no state in {path} reaches success {cfg.curriculum_min}; lower --curriculum-min")
    return pool


def draw_episodes(cfg: VLATrainConfig, pool: list[tuple[int, int]], rng: np.random.Generator) -> list[tuple[int, int, int]]:
    """``rollouts`` (task, state, group) triples: one group over random states (batch) or per state (state)."""
    suite = _suite(cfg)
    n_states = cfg.rollouts if cfg.group_by == "batch" else cfg.rollouts // cfg.per_state
    picks = rng.integers(0, len(pool), size=n_states)
    drawn = []
    for i, p in enumerate(picks):
        t, s = pool[int(p)]
        if s < 0:
            s = int(rng.integers(suite.train_start, suite.max_train_state + 1))
        drawn.append((t, s))
    if cfg.group_by == "batch":
        return [(t, s, 0) for t, s in drawn]
    return [(t, s, g) for g, (t, s) in enumerate(drawn) for _ in range(cfg.per_state)]


def collect(policy: VLAPolicy, cfg: VLATrainConfig, step: int, pool: list[tuple[int, int]],
            timings: dict[str, float]) -> tuple[list[Group], dict[str, Any]]:
    """The kept groups of one step and what was drawn (a pure function of ``(cfg.seed, step)``).

    Under torchrun every rank draws the same episodes and runs its share of them (an episode's seed is drawn
    with it, so its actions do not depend on N); the rewards are gathered, so every rank keeps the same groups,
    each holding all of its episodes' rewards and this rank's rows."""
    rng = np.random.default_rng([cfg.seed, step, 7])
    suite = _suite(cfg)
    world = dist.world()
    kept: list[Group] = []
    want = cfg.rollouts // (cfg.rollouts if cfg.group_by == "batch" else cfg.per_state)
    drawn = successes = 0
    first_rate = None
    states: list[int] = []
    for d in range(cfg.max_draws):
        triples = draw_episodes(cfg, pool, rng)
        seeds = [int(suite.state_seed(t, s)) * 1000 + int(rng.integers(0, 1000)) for t, s, _ in triples]
        mine = world.shard(len(triples))
        env = suite.make_env([triples[i][0] for i in mine], [triples[i][1] for i in mine],
                             noise_seeds=[seeds[i] for i in mine])
        try:
            ep = run_policy(env, policy, [seeds[i] for i in mine], sample=True, temperature=cfg.temperature,
                            record=True, timings=timings)
        finally:
            env.close()
        ok = np.array(dist.gather_shards(ep.success.astype(float).tolist(), len(triples)), dtype=float)
        drawn += len(triples)
        successes += int(ok.sum())
        if first_rate is None:
            first_rate = float(ok.mean())
        states += [s for _, s, _ in triples]
        gids = np.array([g for _, _, g in triples])
        rows_local = np.array(ep.row_episode, dtype=int)  # per row: its episode in this rank's env
        rows_ep = np.array(mine, dtype=int)[rows_local] if len(rows_local) else rows_local  # ... in the draw
        for g in np.unique(gids):
            members = np.nonzero(gids == g)[0]
            r = torch.tensor(ok[members])[None]
            if cfg.dynamic_sampling and bool(zero_variance(r)[0]):
                continue
            pos = {int(e): j for j, e in enumerate(members)}
            rows = [i for i, e in enumerate(rows_ep) if int(e) in pos]
            kept.append(Group(ok[members].tolist(), [ep.frames[i] for i in rows],
                              [env.instructions[rows_local[i]] for i in rows], [ep.tokens[i] for i in rows],
                              [ep.logps[i] for i in rows], [pos[int(rows_ep[i])] for i in rows],
                              [s for k, (_, s, _) in enumerate(triples) if k in pos]))
            if len(kept) == want:
                break
        if len(kept) == want or not cfg.dynamic_sampling:
            break
    info = {"train_success": first_rate, "drawn_success": successes / max(drawn, 1), "episodes_drawn": drawn,
            "draws": d + 1, "groups_kept": len(kept), "episodes_kept": sum(len(g.rewards) for g in kept),
            "rewards": [g.rewards for g in kept]}
    return kept, info


# ---------------------------------------------------------------------------------------------------- the update
@contextmanager
def module_off(module: Any, policy: VLAPolicy) -> Iterator[None]:
    """The frozen policy without the module for the duration (the KL reference)."""
    module.detach()
    try:
        yield
    finally:
        attach(module, policy)


def grpo_update(policy: VLAPolicy, module: Any, opt: torch.optim.Optimizer, groups: list[Group],
                cfg: VLATrainConfig) -> dict[str, Any]:
    """Eq. 7 on the kept groups (advantages of eq. 6 per group) and one optimizer step. Under torchrun the
    groups hold this rank's rows and every episode's reward: the loss is divided by all kept episodes and the
    gradients are summed over ranks."""
    if not groups:
        return {"optimizer_stepped": 0, "loss": 0.0, "grad_norm": 0.0, "kl": 0.0, "clip_frac": 0.0}
    adv_rows: list[float] = []
    frames, instr, tokens, old = [], [], [], []
    for g in groups:
        a = grpo_advantages(torch.tensor([g.rewards], dtype=torch.float64), cfg.scale_std)[0]
        adv_rows += [float(a[m]) for m in g.member]
        frames += g.frames
        instr += g.instructions
        tokens += g.tokens
        old += g.logps
    n_eps = sum(len(g.rewards) for g in groups)
    dev = policy.device
    adv = torch.tensor(adv_rows, dtype=torch.float32, device=dev)
    if tokens:
        tok = torch.from_numpy(np.stack(tokens)).to(dev)
        old_t = torch.from_numpy(np.stack(old)).float().to(dev)
        frames_a = np.stack(frames)
    params = [p for p in module.parameters() if p.requires_grad]
    totals = {"loss": 0.0, "kl": 0.0, "clip": 0.0, "tokens": 0}
    gn = torch.tensor(0.0)
    for _ in range(cfg.epochs):
        opt.zero_grad(set_to_none=True)
        for lo in range(0, len(tokens), cfg.minibatch):
            sl = slice(lo, lo + cfg.minibatch)
            batch = policy.encode(frames_a[sl], instr[sl])
            logp = policy.logprobs(batch, tok[sl], cfg.temperature)
            mask = torch.ones_like(logp)
            # eq. 7 summed over each episode's tokens, averaged over episodes
            loss, ls = clipped_pg_loss(logp, old_t[sl], adv[sl], mask, cfg.eps_low, cfg.eps_high, float(n_eps))
            if cfg.kl_weight > 0:
                with torch.no_grad(), module_off(module, policy):
                    ref = policy.logprobs(batch, tok[sl], cfg.temperature)
                kl = kl_k3(logp, ref, mask, float(n_eps))
                loss = loss + cfg.kl_weight * kl
                totals["kl"] += float(kl_k3(logp.detach(), ref, mask)) * ls.tokens
            loss.backward()
            totals["loss"] += float(loss.detach())
            totals["clip"] += ls.clip_fraction * ls.tokens
            totals["tokens"] += ls.tokens
        dist.sync_grads(params)
        gn = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
    loss_t, kl_t, clip_t, tok_t, rows_t, adv_t = dist.sum_([totals["loss"], totals["kl"], totals["clip"],
                                                            totals["tokens"], len(tokens), float(adv.abs().sum())])
    n_tok = max(1.0, tok_t)
    return {"optimizer_stepped": 1, "loss": loss_t / cfg.epochs, "grad_norm": float(gn),
            "kl": kl_t / n_tok, "clip_frac": clip_t / n_tok, "policy_steps": int(rows_t),
            "adv_abs_mean": adv_t / max(1.0, rows_t)}


# ---------------------------------------------------------------------------------------------------- BC warm start
def bc_warm_start(policy: VLAPolicy, module: Any, cfg: VLATrainConfig) -> dict[str, float]:
    """Train only the module by cross-entropy on expert demonstrations (training states of the trained tasks)."""
    from robosteer.vla.bc import collect_demos

    suite = _suite(cfg)
    demos = collect_demos(cfg.bc_demos, suite.parse_tasks(cfg.tasks), suite=suite)
    tokens = torch.from_numpy(policy.action_tokens(demos.actions))
    params = [p for p in module.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.bc_lr)
    rng = np.random.default_rng([cfg.seed, 11])
    world = dist.world()
    losses = []
    for _ in range(cfg.bc_steps):
        rows = rng.integers(0, len(tokens), size=min(64, len(tokens)))
        dist.need(len(rows), "demonstration rows per step")
        rows_mine = rows[world.shard(len(rows))]  # under torchrun: this rank's share of the batch
        batch = policy.encode(demos.frames[rows_mine], [suite.instructions[t] for t in demos.task[rows_mine]])
        lp = policy.logprobs(batch, tokens[rows_mine])  # [rows, D]
        loss = -lp.sum() / (len(rows) * lp.shape[1])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        dist.sync_grads(params)
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        losses.append(dist.sum_([float(loss.detach())])[0])
    return {"bc_loss_first": losses[0], "bc_loss_last": float(np.mean(losses[-10:])), "bc_rows": int(len(tokens))}


class _ModuleSaver:
    """What :func:`robosteer.runs.save_checkpoint` saves: the module folder."""

    def __init__(self, module: Any):
        self.module = module

    def save(self, path: Path) -> None:
        save_module(self.module, path)


def evaluate_module(policy: VLAPolicy, cfg: VLATrainConfig) -> dict[str, float]:
    from robosteer.vla.evaluate import evaluate_policy

    suite = _suite(cfg)
    res = evaluate_policy(policy, suite.parse_tasks(cfg.tasks), list(range(cfg.eval_states)), 1, suite=suite,
                          distributed=True)
    return {"rate": res["rate"], "episodes": res["episodes"]}


def train_vla(cfg: VLATrainConfig, out: str | Path, resume: bool = False,
              progress: Callable[[int, dict], None] | None = None, stop_after: int | None = None) -> dict[str, Any]:
    """Train (or resume) a steering module with GRPO. ``stop_after``: return after this many steps of this call."""
    cfg.check()
    if not cfg.policy:
        raise RobosteerError("--policy is required (a folder written by `robosteer vla bc`)")
    run = Path(out)
    device = resolve_device(cfg.device)
    world = dist.init(device)
    open_run(run, resume, dist.threads(cfg.threads))
    dist.need(cfg.rollouts, "rollouts per step (--rollouts)")
    dist.agree(cfg)
    pool = train_pool(cfg)
    policy = VLAPolicy.load(cfg.policy, device=str(device), trust_remote_code=cfg.trust_remote_code,
                            unnorm_key=cfg.unnorm_key or None, act_loop=cfg.act_loop)
    start = 0
    if resume:
        check_resume(run, VLATrainConfig(**read_config(run)), cfg, PLACEMENT)
        module = load_module((run / "last").resolve(), policy)
    else:
        module = make_module(cfg.module, policy, cfg.k, cfg.mode)
    params = [p for p in module.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if resume:
        start, _ = restore_train_state(run, opt)
    else:
        run.mkdir(parents=True, exist_ok=True)
    write_config(run, cfg, device)
    logger = MetricsLogger(run)
    last: dict[str, Any] = {}
    t_start = time.perf_counter()
    try:
        if not resume:
            head: dict[str, Any] = {"parameters": sum(p.numel() for p in params)}
            if cfg.bc_steps:
                head.update(bc_warm_start(policy, module, cfg))
            if cfg.eval_every:
                head.update({f"eval/{k}": v for k, v in evaluate_module(policy, cfg).items()})
            logger.log(0, head)
            save_checkpoint(run, _ModuleSaver(module), opt, 0)
        for step in step_range(start, cfg.steps, stop_after):
            timings: dict[str, float] = {}
            t0 = time.perf_counter()
            groups, info = collect(policy, cfg, step, pool, timings)
            t1 = time.perf_counter()
            upd = grpo_update(policy, module, opt, groups, cfg)
            t2 = time.perf_counter()
            done = step + 1
            last = {**info, **upd, "time_rollout_s": t1 - t0, "time_learn_s": t2 - t1,
                    **{f"time_{k}_s": v for k, v in timings.items()}}
            if due(done, cfg.eval_every, cfg.steps):
                last.update({f"eval/{k}": v for k, v in evaluate_module(policy, cfg).items()})
            logger.log(done, last)
            if due(done, cfg.save_every, cfg.steps):
                save_checkpoint(run, _ModuleSaver(module), opt, done)
            if progress and world.main:
                progress(done, last)
    finally:
        logger.close()
        module.detach()  # a prefix patches attention process-wide until detached
    done = start + len(step_range(start, cfg.steps, stop_after))
    return {"run": str(run), "step": done, "wall_s": time.perf_counter() - t_start,
            **{k: v for k, v in last.items() if k != "rewards"}}


def read_metrics(run: str | Path) -> list[dict[str, Any]]:
    path = Path(run) / "metrics.jsonl"
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln] if path.exists() else []


__all__ = ["Group", "VLATrainConfig", "bc_warm_start", "collect", "draw_episodes", "grpo_update", "module_off",
           "read_metrics", "train_pool", "train_vla"]
