"""RL for planners: advantages (GRPO / RLOO / PPO bandit), clipped losses, the streaming trainer."""

from robosteer.rl.advantages import (
    grpo_advantages,
    ppo_bandit_advantages,
    rloo_advantages,
    stage_advantages,
    zero_variance,
)
from robosteer.rl.losses import clipped_pg_loss, kl_k3, token_entropy, value_loss

__all__ = ["clipped_pg_loss", "grpo_advantages", "kl_k3", "ppo_bandit_advantages", "rloo_advantages",
           "stage_advantages", "token_entropy", "value_loss", "zero_variance"]
