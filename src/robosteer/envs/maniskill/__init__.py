"""ManiSkill3 memory tasks (the ``sims`` extra). ``tasks`` registers ``maniskill/<Task>`` without importing
ManiSkill; ``vec_env`` (imported on first use) runs them."""
