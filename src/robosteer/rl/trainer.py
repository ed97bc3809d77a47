"""Streaming GRPO / RLOO / PPO for a planner on simulator reward ("Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL", sections 3.2-3.3).

One optimizer step:

1. draw groups: a group is K episodes on the *same* train seed (same initial state and, in MemTable, the same
   actor and slip noise: the K episodes differ only by what the planner sampled). The lock-step driver runs
   every episode of the step together, one batched ``generate`` per round;
2. reward each episode (dense progress in [0, 1] by default, or binary success); DAPO dynamic sampling drops
   groups whose rewards are all equal (no signal) and keeps drawing until ``groups_per_step`` groups are kept
   or ``max_groups_drawn`` is spent (GRPO and RLOO; PPO keeps every group). ``draw_all`` rolls the whole
   budget out in one lock-step batch instead and keeps the first ``groups_per_step`` informative groups in draw
   order: on a GPU a round costs about the same for 128 episodes as for 384, so one long batch beats three;
3. advantages: GRPO ``r - mean`` (optionally / std), RLOO leave-one-out, PPO ``r - V(state)`` per call from
   a scalar value head on the planner's pooled features;
4. the clipped surrogate (asymmetric clip) on every planner call of every kept episode, subgoal and keyframe
   tokens alike, with Dr.GRPO constant normalization (divide by ``episodes * max_new_tokens``), plus
   ``beta_kl`` times the k3 KL to the frozen warm start.

Run folder: ``config.json``, ``metrics.jsonl`` (one line per step, with each episode's reward), ``tb/``,
``checkpoints/NNNNNN`` + ``last``. ``--resume`` restores model, optimizer, value head and sampler state; the
groups of step ``s`` are a pure function of ``(seed, s)``, so a resumed run continues as if never stopped.

Under torchrun (``--devices N``, :mod:`robosteer.dist`) each rank rolls out its share of every draw's groups
(the episodes' sampling seeds are drawn per episode, so they do not depend on N) and learns on its kept
groups with the global Dr.GRPO constant; the gradients are summed over ranks.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from robosteer import dist
from robosteer.envs.registry import SPLITS, resolve_tasks, split_seeds
from robosteer.errors import RobosteerError
from robosteer.eval.diagnostics import coordinate_spread
from robosteer.memory.window import MemoryMode
from robosteer.planners.base import load_planner, require_trainable
from robosteer.planners.contract import parse_output
from robosteer.rl.config import RLConfig
from robosteer.rl.advantages import (
    grpo_advantages,
    ppo_bandit_advantages,
    rloo_advantages,
    stage_advantages,
    zero_variance,
)
from robosteer.rl.losses import clipped_pg_loss, kl_k3, token_entropy, value_loss
from robosteer.rollout import RolloutConfig, RolloutStats, rollout
from robosteer.rollout.driver import collector_paused
from robosteer.runs import (MetricsLogger, check_resume, due, open_run, read_config, resolve_device,
                            restore_train_state, save_checkpoint, step_range, write_config)

class ValueHead(nn.Module):
    """Scalar value of a planner call from the planner's pooled features (read detached: the value loss does
    not move the policy)."""

    def __init__(self, dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, dim), nn.Tanh(), nn.Linear(dim, 1))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features.detach())[..., 0]


def _train_seed(rng: np.random.Generator) -> int:
    lo, hi = SPLITS["train"]
    return int(rng.integers(lo, hi))


@dataclass
class _Group:
    seed: int
    results: list[Any]
    records: list[list[tuple[Any, Any]]]
    rewards: list[float]
    parsed: list[list[Any]]  # per episode, per planner call: the parsed output (ParsedOutput)

    @property
    def valid(self) -> list[list[bool]]:
        return [[p.valid for p in ps] for ps in self.parsed]


def _summary(g: _Group) -> dict[str, Any]:
    """What every rank needs to know of a group another rank rolled out (DAPO's decision, the metrics)."""
    ps = [p for eps in g.parsed for p in eps]
    return {"rewards": g.rewards, "success": [bool(r.success) for r in g.results], "valid": [p.valid for p in ps],
            "coords": [(p.subgoal.a, p.subgoal.b) for p in ps if p.valid]}


def collect_groups(planner: Any, cfg: RLConfig, step: int) -> tuple[list[_Group], dict[str, Any]]:
    """Draw groups for optimizer step ``step`` (deterministic in ``(cfg.seed, step)``); DAPO filtering.

    Under torchrun every rank draws the same seeds, rolls out its share of each draw's groups
    (:meth:`robosteer.dist.World.shard`) and learns what the others drew (rewards, validity), so all ranks keep
    the same groups and stop drawing together; the groups returned are this rank's kept ones and
    ``info["groups_kept"]`` counts every rank's. The cyclic garbage collector is off meanwhile (see
    :func:`robosteer.rollout.driver.collector_paused`)."""
    with collector_paused():
        return _collect_groups(planner, cfg, step)


def _collect_groups(planner: Any, cfg: RLConfig, step: int) -> tuple[list[_Group], dict[str, Any]]:
    rng = np.random.default_rng([cfg.seed, step])
    rcfg = RolloutConfig(memory=MemoryMode.parse(cfg.memory), sample=True, temperature=cfg.temperature,
                         workers=cfg.workers, procs=cfg.procs)
    world = dist.world()
    kept: list[_Group] = []
    drawn: list[dict[str, Any]] = []  # summaries of every rank's groups, in draw order
    n_kept = 0
    stats = RolloutStats()
    t0 = time.perf_counter()
    dropping = cfg.dynamic_sampling and cfg.algo in ("grpo", "rloo")
    tasks = resolve_tasks(cfg.task)
    while n_kept < cfg.groups_per_step and len(drawn) < cfg.groups_budget:
        if not drawn:  # the first draw: what is needed, or (draw_all) the whole budget in one lock-step batch
            n_new = cfg.groups_budget if cfg.draw_all and dropping else cfg.groups_per_step
        else:
            n_new = min(cfg.groups_per_step - n_kept, cfg.groups_budget - len(drawn))
        seeds = [_train_seed(rng) for _ in range(n_new)]
        sample_seeds = [int(x) for x in rng.integers(2**62, size=n_new * cfg.group_size)]
        # a suite: one task per group (drawn after the seeds, so a one-task run's stream is unchanged)
        group_tasks = [tasks[int(j)] for j in rng.integers(len(tasks), size=n_new)] if len(tasks) > 1 else tasks * n_new
        k = cfg.group_size
        mine = world.shard(n_new)
        res: dict[int, Any] = {}
        record: dict[int, Any] = {}
        for task in dict.fromkeys(group_tasks[g] for g in mine):  # one lock-step rollout per task of this draw
            eps = [g * k + j for g in mine if group_tasks[g] == task for j in range(k)]
            rec: list = []
            out = rollout(task, [seeds[e // k] for e in eps], planner, rcfg, cfg.difficulty, stats=stats,
                          record=rec, sample_seeds=[sample_seeds[e] for e in eps])
            for e, r, rc in zip(eps, out, rec):
                res[e], record[e] = r, rc
        local: dict[int, _Group] = {}
        for g in mine:
            rs = [res[g * k + j] for j in range(k)]
            rewards = [float(r.success) if cfg.reward == "binary" else float(r.progress) for r in rs]
            recs = [record[g * k + j] for j in range(k)]
            parsed = [[parse_output(c.text, len(req.window)) for req, c in rec] for rec in recs]
            local[g] = _Group(seeds[g], rs, recs, rewards, parsed)
        for g, summ in enumerate(dist.gather_shards([_summary(local[g]) for g in mine], n_new)):
            drawn.append(summ)
            if n_kept < cfg.groups_per_step and (
                    not dropping or not bool(zero_variance(torch.tensor([summ["rewards"]]))[0])):
                n_kept += 1
                if g in local:
                    kept.append(local[g])
    rollout_s = time.perf_counter() - t0
    all_r = [r for g in drawn for r in g["rewards"]]
    valid = [v for g in drawn for v in g["valid"]]
    spread = coordinate_spread([xy for g in drawn for xy in g["coords"]])
    info = {
        "reward_mean": float(np.mean(all_r)), "reward_std": float(np.std(all_r)),
        "group_reward_std": float(np.mean([np.std(g["rewards"]) for g in drawn])),
        "success": float(np.mean([s for g in drawn for s in g["success"]])),
        "groups_drawn": len(drawn), "groups_kept": n_kept,
        "zero_variance_frac": float(np.mean([bool(zero_variance(torch.tensor([g["rewards"]]))[0]) for g in drawn])),
        "invalid_rate": float(np.mean([not v for v in valid])) if valid else 0.0,
        "coord_std_x": spread["std_x"], "coord_std_y": spread["std_y"], "coord_collapsed": spread["collapsed"],
        "planner_calls": len(valid),
        "time_generate_s": stats.generate_s, "time_env_s": rollout_s - stats.generate_s,
        "rewards": [round(r, 4) for r in all_r],
    }
    return kept, info


def _pad(lists: list[list[float]], t: int, device: torch.device) -> torch.Tensor:
    out = torch.zeros(len(lists), t)
    for i, v in enumerate(lists):
        out[i, : min(t, len(v))] = torch.tensor(v[:t])
    return out.to(device)


_NO_STEP = {"optimizer_stepped": 0, "loss": 0.0, "grad_norm": 0.0, "kl": 0.0, "entropy": 0.0, "clip_frac": 0.0,
            "value_loss": 0.0}


def rl_step(planner: Any, ref: Any | None, value: ValueHead | None, opt: torch.optim.Optimizer,
            vopt: torch.optim.Optimizer | None, groups: list[_Group], cfg: RLConfig,
            n_episodes: int | None = None) -> dict[str, Any]:
    """The losses and one optimizer step on the kept groups. ``n_episodes``: the kept episodes of every rank
    (under torchrun ``groups`` are this rank's; default: these groups' episodes), the Dr.GRPO constant."""
    n_eps = sum(len(g.rewards) for g in groups) if n_episodes is None else n_episodes
    if not n_eps:
        return dict(_NO_STEP)
    seq_req, seq_comp, seq_ep, seq_bad, seq_stage = [], [], [], [], []
    for gi, g in enumerate(groups):
        for k, (rec, valid) in enumerate(zip(g.records, g.valid)):
            for (req, c), ok in zip(rec, valid):
                if c.token_ids:
                    seq_req.append(req), seq_comp.append(c), seq_ep.append(gi * len(g.records) + k)
                    seq_bad.append(not ok), seq_stage.append(int(req.aux.get("stage", 0)))
    n_seq = int(dist.sum_([len(seq_req)])[0])
    if not n_seq:
        return dict(_NO_STEP)
    # minibatches of like sequences: a chunk is padded to its longest prompt, completion and frame list, so
    # sorting by those leaves little padding (the gradient is the same sum in another order)
    order = sorted(range(len(seq_req)), key=lambda i: (len(seq_req[i].keyframes) + len(seq_req[i].window),
                                                        len(seq_req[i].instruction), len(seq_comp[i].token_ids)))
    seq_req, seq_comp, seq_ep, seq_bad, seq_stage = ([xs[i] for i in order]
                                                     for xs in (seq_req, seq_comp, seq_ep, seq_bad, seq_stage))
    rewards = torch.tensor([g.rewards for g in groups]) if groups else torch.zeros(0, cfg.group_size)  # [G, K] here
    ep_r = rewards.flatten()
    dev = planner.device
    bad = torch.tensor(seq_bad, dtype=torch.bool)
    adv = torch.zeros(len(seq_req))
    if cfg.algo in ("grpo", "rloo") and seq_req:
        a = grpo_advantages(rewards, cfg.scale_std) if cfg.algo == "grpo" else rloo_advantages(rewards)
        k_size = a.shape[1]
        if cfg.credit == "stage":
            reach = torch.tensor([[float("inf") if r.success else max((c.stage for c in r.calls), default=0)
                                   for r in g.results] for g in groups])
            per_call = stage_advantages(rewards, reach, torch.tensor([e // k_size for e in seq_ep]),
                                        torch.tensor([e % k_size for e in seq_ep]), torch.tensor(seq_stage),
                                        leave_one_out=cfg.algo == "rloo", scale_std=cfg.scale_std)
        else:
            per_call = a.flatten()[seq_ep]
        adv = _invalid_gets_the_worst(per_call, a.min(dim=1).values[[e // k_size for e in seq_ep]], bad)
    norm = float(n_eps * planner.cfg.max_new_tokens)  # Dr.GRPO: a constant, not each sequence's length
    kl_w = cfg.kl_weight
    t = max((len(c.token_ids) for c in seq_comp), default=1)
    old = _pad([c.logprobs for c in seq_comp], t, dev)
    totals = {"loss": 0.0, "kl": 0.0, "entropy": 0.0, "clip": 0.0, "tokens": 0.0, "vloss": 0.0}
    gn = torch.tensor(0.0)
    params = planner.trainable_parameters()
    for _epoch in range(cfg.epochs):
        if cfg.algo == "ppo":
            with torch.no_grad():
                v_all = torch.cat([value(planner.features(seq_req[i : i + cfg.minibatch]))
                                   for i in range(0, len(seq_req), cfg.minibatch)] or [torch.zeros(0)]).cpu()
            adv = ppo_bandit_advantages(ep_r[seq_ep], v_all)
            # the worst advantage of the whole batch (every rank's), never positive
            worst = -dist.max_([-float(adv.min()) if len(adv) else float("-inf")])[0]
            adv = _invalid_gets_the_worst(adv, torch.full_like(adv, min(worst, 0.0)), bad)
        opt.zero_grad(set_to_none=True)
        for lo in range(0, len(seq_req), cfg.minibatch):
            sl = slice(lo, lo + cfg.minibatch)
            reqs, comps = seq_req[sl], seq_comp[sl]
            st = planner.token_stats(reqs, [c.token_ids for c in comps])
            logits, tgt, mask = st["logits"], st["targets"], st["mask"]
            logp_all = torch.log_softmax(logits / cfg.temperature, dim=-1)
            logp = logp_all.gather(-1, tgt.clamp(min=0)[..., None])[..., 0] * mask
            tt = logp.shape[1]
            o = old[sl, :tt]
            loss, ls = clipped_pg_loss(logp, o, adv[sl].to(dev).float(), mask, cfg.eps_low, cfg.eps_high, norm)
            if kl_w > 0 and ref is not None:
                with torch.no_grad():
                    ref_lp = ref.logprobs(reqs, [c.token_ids for c in comps], temperature=cfg.temperature)[:, :tt]
                kl = kl_k3(logp, ref_lp, mask, norm)
                loss = loss + kl_w * kl
                totals["kl"] += float(kl_k3(logp.detach(), ref_lp, mask)) * ls.tokens
            loss.backward()
            with torch.no_grad():
                totals["entropy"] += float(token_entropy(logits.detach() / cfg.temperature, mask)) * ls.tokens
            totals["loss"] += float(loss.detach())
            totals["clip"] += ls.clip_fraction * ls.tokens
            totals["tokens"] += ls.tokens
        dist.sync_grads(params)
        gn = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        if cfg.algo == "ppo":
            vopt.zero_grad(set_to_none=True)
            for lo in range(0, len(seq_req), cfg.minibatch):
                sl = slice(lo, lo + cfg.minibatch)
                v = value(planner.features(seq_req[sl]))
                vl = value_loss(v, ep_r[seq_ep][sl].to(dev)) * (len(seq_req[sl]) / n_seq)
                vl.backward()
                totals["vloss"] += float(vl.detach())
            dist.sync_grads(value.parameters())
            vopt.step()
    keys = ("loss", "kl", "entropy", "clip", "tokens", "vloss")
    totals = dict(zip(keys + ("adv",), dist.sum_([totals[k] for k in keys] + [float(adv.abs().sum())])))
    n_tok = max(1.0, totals["tokens"])
    return {"optimizer_stepped": 1, "loss": totals["loss"] / cfg.epochs, "grad_norm": float(gn),
            "kl": totals["kl"] / n_tok, "entropy": totals["entropy"] / n_tok, "clip_frac": totals["clip"] / n_tok,
            "value_loss": totals["vloss"] / cfg.epochs, "sequences": n_seq, "adv_abs_mean": totals["adv"] / n_seq}


def _invalid_gets_the_worst(adv: torch.Tensor, worst: torch.Tensor, bad: torch.Tensor) -> torch.Tensor:
    """An invalid output executes nothing, so it earns no share of its episode's outcome: it gets the worst
    advantage of its group (never a positive one). Without this, a malformed first answer followed by a lucky
    retry was reinforced, and the invalid rate climbed during GRPO (0% -> 27% in 9 steps)."""
    return torch.where(bad, torch.minimum(worst, torch.zeros_like(worst)), adv)


def evaluate_planner(planner: Any, cfg: RLConfig, episodes: int, split: str = "val") -> dict[str, float]:
    """Greedy streaming evaluation (the evaluator's protocol) on the first ``episodes`` seeds of ``split``."""
    from robosteer.eval.evaluator import summarize

    tasks = resolve_tasks(cfg.task)
    per = max(1, episodes // len(tasks))  # a suite: the episodes shared among its tasks
    rcfg = RolloutConfig(memory=MemoryMode.parse(cfg.memory), workers=cfg.workers, procs=cfg.procs)
    res = []
    for t in tasks:  # under torchrun each rank runs its share of the seeds
        seeds = split_seeds(split, per)
        mine = [seeds[i] for i in dist.world().shard(len(seeds))]
        res += dist.gather_shards(rollout(t, mine, planner, rcfg, cfg.difficulty) if mine else [], len(seeds))
    s = summarize(res)
    return {"success": s["success_rate_all"], "success_valid": s["success_rate"], "progress": s["mean_progress"],
            "valid_episodes": s["valid_episodes"]}


def train_rl(cfg: RLConfig, out: str | Path, resume: bool = False,
             progress: Callable[[int, dict], None] | None = None, stop_after: int | None = None) -> dict[str, Any]:
    """Train (or resume) a planner with GRPO / RLOO / PPO. ``stop_after``: return after this many steps of
    this call (tests of resume)."""
    cfg.check()
    if not cfg.init and not cfg.hf.get("model"):
        raise RobosteerError("--init is required (a warm-start checkpoint, e.g. ckpt:runs/sft/last), or "
                             "--planner hf --model PATH to start from a base checkpoint")
    run = Path(out)
    device = resolve_device(cfg.device)
    world = dist.init(device)
    open_run(run, resume, dist.threads(cfg.threads))
    dist.need(cfg.groups_per_step, "groups per step (--groups)")
    if world.size > 1 and cfg.workers and not os.environ.get("ROBOSTEER_RAY_ADDRESS"):
        raise dist.RankError("--ray-workers with several processes needs one Ray cluster for all of them: start "
                             "one (ray start --head) and set ROBOSTEER_RAY_ADDRESS (docs/distributed.md)")
    dist.agree(cfg)
    init = cfg.init
    if resume:
        check_resume(run, RLConfig(**read_config(run)), cfg)
        ckpt = (run / "last").resolve()
        planner = load_planner(str(ckpt))
    elif init:
        planner = load_planner(init)
    else:
        from robosteer.planners.hf import HFConfig, HFPlanner

        planner = HFPlanner(HFConfig.from_dict(cfg.hf))
    planner = require_trainable(planner, init)
    if cfg.freeze != "none":
        planner.freeze(cfg.freeze)
    planner.to(device)
    ref = planner.reference_for(init, device) if cfg.kl_weight > 0 else None
    opt = torch.optim.AdamW(planner.trainable_parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    value = vopt = None
    if cfg.algo == "ppo":
        with torch.random.fork_rng(devices=[]):  # the training seed initializes the value head
            torch.manual_seed(cfg.seed)
            value = ValueHead(planner.feature_dim).to(device)
        vopt = torch.optim.Adam(value.parameters(), lr=cfg.value_lr)
    start = 0
    if resume:
        start, state = restore_train_state(run, opt)
        planner.set_sampler_state(state["sampler"])
        if value is not None:
            value.load_state_dict(state["value"])
            vopt.load_state_dict(state["value_opt"])
    else:
        run.mkdir(parents=True, exist_ok=True)
    write_config(run, cfg, device)
    logger = MetricsLogger(run)
    t_start = time.perf_counter()
    last: dict[str, Any] = {}
    cum_stepped = 0
    if resume and (run / "metrics.jsonl").exists():
        cum_stepped = sum(json.loads(ln).get("optimizer_stepped", 0)
                          for ln in (run / "metrics.jsonl").read_text().splitlines() if ln)
    if not resume and cfg.eval_every:
        ev = evaluate_planner(planner, cfg, cfg.eval_episodes)
        logger.log(0, {f"eval/{k}": v for k, v in ev.items()})
    try:
        for step in step_range(start, cfg.steps, stop_after):
            t0 = time.perf_counter()
            planner.model.eval()  # no dropout anywhere; eval mode for rollouts, train for the update
            groups, info = collect_groups(planner, cfg, step)
            t1 = time.perf_counter()
            planner.model.train()
            upd = rl_step(planner, ref, value, opt, vopt, groups, cfg, info["groups_kept"] * cfg.group_size)
            t2 = time.perf_counter()
            done = step + 1
            cum_stepped += upd["optimizer_stepped"]
            last = {**info, **upd, "cum_optimizer_steps": cum_stepped, "time_learn_s": t2 - t1,
                    "time_step_s": t2 - t0}
            if due(done, cfg.eval_every, cfg.steps):
                ev = evaluate_planner(planner, cfg, cfg.eval_episodes)
                last.update({f"eval/{k}": v for k, v in ev.items()})
            logger.log(done, last)
            if due(done, cfg.save_every, cfg.steps):
                extra = {"sampler": planner.sampler_state()}
                if value is not None:
                    extra.update(value=value.state_dict(), value_opt=vopt.state_dict())
                save_checkpoint(run, planner, opt, done, extra)
            if progress and world.main:
                progress(done, last)
    finally:
        logger.close()
    done = start + len(step_range(start, cfg.steps, stop_after))
    return {"run": str(run), "step": done, "wall_s": time.perf_counter() - t_start,
            "device": str(device), **{k: v for k, v in last.items() if k != "rewards"}}


__all__ = ["ValueHead", "collect_groups", "evaluate_planner", "rl_step", "train_rl"]
