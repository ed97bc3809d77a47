"""Studies: named presets, a resumable runner and a report, one package.

The memory-planner study (``robosteer demo``) is :func:`run_study`; the frozen-VLA prompt study
(``robosteer demo --study prompt``) is :mod:`.prompt` with its page in :mod:`.prompt_report`. Its parts are shared by design: presets
are frozen dataclasses (:mod:`.presets`), results aggregate evaluation summaries over seed sets
(:mod:`.results`), stages are timed in a resumable ledger and conditions run in worker processes
(:mod:`.stages`), and the report (:mod:`.report`) builds its page from sections of tables, plots and videos
that read only presets and results.
"""

from robosteer.study.presets import BASELINES, LABELS, STUDY_PRESETS, StudyPreset, eval_seed_sets, get_preset

__all__ = ["BASELINES", "LABELS", "STUDY_PRESETS", "StudyPreset", "eval_seed_sets", "get_preset", "run_study"]


def run_study(*args, **kwargs):  # noqa: ANN002, ANN003  (imported on use: the runner pulls in the trainers)
    from robosteer.study.runner import run_study as run

    return run(*args, **kwargs)
