"""RL for planners: advantages (GRPO / RLOO / PPO bandit), clipped losses, the streaming trainer.

The functions below import torch, so they load on first use: ``robosteer.rl.config`` (read by the CLI) stays
light.
"""

_EXPORTS = {"grpo_advantages": "advantages", "ppo_bandit_advantages": "advantages", "rloo_advantages": "advantages",
            "stage_advantages": "advantages", "zero_variance": "advantages", "clipped_pg_loss": "losses",
            "kl_k3": "losses", "token_entropy": "losses", "value_loss": "losses"}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"robosteer.rl.{_EXPORTS[name]}"), name)
    raise AttributeError(name)
