from robosteer.rollout.driver import RolloutConfig, RolloutStats, rollout
from robosteer.rollout.episode import DEFAULT_ORACLE_STAGES, CallRecord, EpisodeResult, SubgoalCommand, run_episode

__all__ = ["DEFAULT_ORACLE_STAGES", "CallRecord", "EpisodeResult", "RolloutConfig", "RolloutStats", "SubgoalCommand",
           "rollout", "run_episode"]
