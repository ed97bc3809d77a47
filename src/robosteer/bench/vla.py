"""One timed step of ``robosteer vla train``, shared by ``benchmarks/bench_vla.py`` and
``benchmarks/bench_vla_7b.py``."""

from __future__ import annotations

from typing import Any, Callable


def grpo_step(policy: Any, kind: str, task: str, rollouts: int, sync: Callable[[], Any] | None = None,
              minibatch: int = 0) -> dict:
    """Seconds of one GRPO step with a ``kind`` module: rollouts (by part) and the update (``sync``: called
    before each clock reading, e.g. ``torch.cuda.synchronize``; ``minibatch``: the update's policy steps per
    backward pass, 0 for the trainer's default)."""
    import time

    from robosteer.vla.config import VLATrainConfig
    from robosteer.vla.modules import make_module
    from robosteer.vla.trainer import collect, grpo_update, train_pool

    cfg = VLATrainConfig(module=kind, tasks=task, rollouts=rollouts, dynamic_sampling=False,
                         **({"minibatch": minibatch} if minibatch else {}))
    mod = make_module(kind, policy, cfg.k)
    try:
        import torch

        opt = torch.optim.AdamW([p for p in mod.parameters() if p.requires_grad], lr=cfg.lr)
        parts: dict[str, float] = {}
        sync = sync or (lambda: None)
        sync()
        t0 = time.perf_counter()
        groups, info = collect(policy, cfg, 0, train_pool(cfg), parts)
        sync()
        t1 = time.perf_counter()
        upd = grpo_update(policy, mod, opt, groups, cfg)
        sync()
        t2 = time.perf_counter()
    finally:
        mod.detach()
    split = {**{k: round(v, 4) for k, v in parts.items()}, "learn": round(t2 - t1, 4)}
    return {"module": kind, "task": task, "rollouts": rollouts, "policy_steps": upd.get("policy_steps", 0),
            "seconds": round(t2 - t0, 4), "rollout_s": round(t1 - t0, 4), "split_s": split,
            "train_success": info["train_success"]}


__all__ = ["grpo_step"]
