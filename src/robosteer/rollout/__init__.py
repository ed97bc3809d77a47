"""Rollouts: episode generators, episodes in lock-step, the local driver and Ray workers."""

from robosteer.rollout.driver import rollout
from robosteer.rollout.episode import DEFAULT_ORACLE_STAGES, CallRecord, EpisodeResult, SubgoalCommand, run_episode
from robosteer.rollout.group import (EpisodeGroup, RolloutConfig, RolloutStats, answer_round, make_vec_env,
                                     oracle_stages_for, request_seed)

__all__ = ["DEFAULT_ORACLE_STAGES", "CallRecord", "EpisodeGroup", "EpisodeResult", "RolloutConfig", "RolloutStats",
           "SubgoalCommand", "answer_round", "make_vec_env", "oracle_stages_for", "request_seed", "rollout",
           "run_episode"]
