"""The prompt-steering study behind ``robosteer demo --study prompt``: one command, resumable stage by stage.

It asks the questions of "Lightweight Adaptation of Pretrained Robot Manipulation Systems", section 4, on the
embedded default (MemTable-Goal and the behaviour-cloned tiny VLA):

1. the frozen policy: behaviour cloning (``vla bc``) and its per-task table on the evaluation states (table 5);
2. vanilla on the study task's evaluation states, one trial per seed set, and the state diagnostic of those
   outcomes (per-state success, intraclass correlation; figure 6);
3. the curriculum's diagnostic on *training* states (never the evaluation states);
4. GRPO rows, each from the same frozen policy: soft prompt and attention prefix, each grouped by batch (the
   paper's setting) and by initial state; the curriculum prefix (section 4.3.4); BC warm start then GRPO
   of the soft prompt (section 4.3.5);
5. every row evaluated on the same (state, trial) episodes as vanilla: mean +- std over the seed sets, a
   pooled Wilson interval and the exact McNemar test against vanilla (:func:`robosteer.eval.compare.compare_files`);
6. ``report.md`` / ``report.html`` with the training curves (rollouts faded), the gradient norms of the two
   modules (figure 8) and the per-state success plot, and ``study.json`` with every number.

A rerun skips finished stages and resumes a GRPO run that was cut off (``vla train --resume``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from robosteer.errors import RobosteerError
from robosteer.study.prompt_report import write_prompt_report

PAPER = "Lightweight Adaptation of Pretrained Robot Manipulation Systems"


@dataclass(frozen=True)
class PromptPreset:
    name: str
    bc: dict[str, Any]  # BCConfig fields of the frozen policy
    task: str  # the goal task trained on and evaluated (the paper trains on one task)
    steps: int  # GRPO steps per row (the paper ran ~43-63)
    eval_states: int = 50
    eval_sets: int = 5  # seed set j = trial j on every evaluation state
    bc_eval_trials: int = 1  # the per-task table: trials per evaluation state of every task (0: none)
    diag_states: int = 50  # training states in the curriculum's diagnostic
    diag_trials: int = 10
    warm_steps: int = 100  # BC warm start: supervised steps on the module before GRPO
    train: dict[str, Any] = field(default_factory=dict)  # VLATrainConfig overrides shared by every row


def _bc(**kw: Any) -> dict[str, Any]:
    return kw


PROMPT_PRESETS: dict[str, PromptPreset] = {
    # a smoke run of every stage (at most ~3 minutes on 2 cores): too small to decide anything
    "quick": PromptPreset("quick", _bc(tasks="press_button", demos_per_task=16, steps=300, batch=32, hidden=32,
                                       layers=1, heads=2, keypoints=8),
                          task="press_button", steps=2, eval_states=10, eval_sets=2, bc_eval_trials=0,
                          diag_states=6, diag_trials=2, warm_steps=5, train={"k": 4}),
    # the study at this machine's scale (at most ~25 minutes on 2 cores)
    "default": PromptPreset("default", _bc(), task="blue_on_pad", steps=30),
}

# (row name, VLATrainConfig overrides); "curriculum" and "warm" are filled from the preset
ROWS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("soft_prompt-batch", {"module": "soft_prompt", "group_by": "batch"}),
    ("soft_prompt-state", {"module": "soft_prompt", "group_by": "state"}),
    ("prefix-batch", {"module": "prefix", "group_by": "batch"}),
    ("prefix-state", {"module": "prefix", "group_by": "state"}),
    ("prefix-curriculum", {"module": "prefix", "group_by": "batch", "curriculum": True}),
    # section 4.3.5 warm-starts the soft prompt, with 16 rollouts a step
    ("soft_prompt-bc_warm_start", {"module": "soft_prompt", "group_by": "batch", "warm": True, "rollouts": 16}),
)
LABELS = {"vanilla": "vanilla (frozen policy)", "soft_prompt-batch": "soft prompt, grouped by batch",
          "soft_prompt-state": "soft prompt, grouped by state", "prefix-batch": "prefix, grouped by batch",
          "prefix-state": "prefix, grouped by state", "prefix-curriculum": "prefix, curriculum (by batch)",
          "soft_prompt-bc_warm_start": "soft prompt, BC warm start then GRPO (by batch, 16 rollouts)"}


def get_prompt_preset(name: str) -> PromptPreset:
    if name not in PROMPT_PRESETS:
        from robosteer.registry import did_you_mean

        raise RobosteerError(f"unknown prompt-study preset {name!r}{did_you_mean(name, list(PROMPT_PRESETS))}; "
                             f"choose {' | '.join(PROMPT_PRESETS)}")
    return PROMPT_PRESETS[name]


def per_set_rates(result: dict[str, Any], sets: int) -> list[float]:
    """Success of each seed set (trial j of every state) of a one-task evaluation."""
    outcomes = result["tasks"][0]["outcomes"]
    rates = []
    for j in range(sets):
        oks = [v for k, v in outcomes.items() if int(k.split("/")[1]) == j]
        rates.append(float(np.mean(oks)) if oks else 0.0)
    return rates


def row_summary(name: str, result: dict[str, Any], sets: int) -> dict[str, Any]:
    from robosteer.eval.stats import mean_std

    per = per_set_rates(result, sets)
    m, sd = mean_std(per)
    return {"name": name, "label": LABELS.get(name, name), "successes": result["successes"],
            "episodes": result["episodes"], "success_mean": m, "success_std": sd, "per_set": per,
            "pooled": result["rate"], "pooled_ci95": result["ci95"]}


def train_summary(run: Path) -> dict[str, Any]:
    from robosteer.vla.trainer import read_metrics

    ms = [m for m in read_metrics(run) if m["step"] > 0]
    gn = [m["grad_norm"] for m in ms if m.get("optimizer_stepped")]
    return {"steps": len(ms), "optimizer_steps": len(gn), "episodes_drawn": sum(m["episodes_drawn"] for m in ms),
            "train_success_mean": float(np.mean([m["train_success"] for m in ms])) if ms else 0.0,
            "grad_norm_median": float(np.median(gn)) if gn else 0.0,
            "grad_norm_range": [float(min(gn)), float(max(gn))] if gn else [0.0, 0.0],
            "parameters": read_metrics(run)[0].get("parameters", 0) if ms else 0,
            "wall_s": float(sum(m.get("time_rollout_s", 0) + m.get("time_learn_s", 0) for m in ms))}


def run_prompt_study(preset: str | PromptPreset, out: str | Path, log: Callable[[str], None] = print,
                     threads: int = 0, command: str = "") -> dict[str, Any]:
    """Run (or resume) the prompt-steering study into ``out``; returns what ``study.json`` holds."""
    import torch

    from robosteer.envs.memtable.goal import GOAL_TASKS, N_EVAL_STATES, TRAIN_STATES_START, task_id
    from robosteer.eval.compare import compare_files
    from robosteer.study.stages import StageLedger
    from robosteer.vla.bc import train_bc
    from robosteer.vla.config import BCConfig, VLATrainConfig
    from robosteer.vla.evaluate import evaluate_policy, write_eval
    from robosteer.vla.modules import load_module
    from robosteer.vla.policy import VLAPolicy
    from robosteer.vla.states import plot_states, state_diagnostic, write_state_diagnostic
    from robosteer.vla.trainer import train_vla

    p = get_prompt_preset(preset) if isinstance(preset, str) else preset
    t = task_id(p.task)
    if not 1 <= p.eval_states <= N_EVAL_STATES:
        raise RobosteerError(f"eval_states must be in 1..{N_EVAL_STATES}, got {p.eval_states}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if threads:
        torch.set_num_threads(threads)
    stages = StageLedger(log, out / "stages.json", tag="prompt")
    states = list(range(p.eval_states))
    policy_dir = out / "policy"

    # 1. the frozen policy
    bc_cfg = BCConfig(**{**p.bc, "eval_trials": p.bc_eval_trials, "threads": threads})
    if not (policy_dir / "bc_config.json").exists():
        if (policy_dir / "config.json").exists():  # cut off between saving and the closing evaluation
            import shutil

            shutil.rmtree(policy_dir)
        stages.run("behaviour cloning", lambda: train_bc(bc_cfg, policy_dir, progress=True))
    bc_info = json.loads((policy_dir / "bc_config.json").read_text())
    if (policy_dir / "eval.json").exists():  # the per-task table of the closing evaluation
        ev = json.loads((policy_dir / "eval.json").read_text())
        bc_info["eval"] = {"rate": ev["rate"], "ci95": ev["ci95"], "episodes": ev["episodes"],
                           "per_task": {r["task"]: r["rate"] for r in ev["tasks"]}}

    def evaluate(name: str, module: Path | None) -> dict[str, Any]:
        path = out / "evals" / f"{name}.json"
        if path.exists():
            return json.loads(path.read_text())
        pol = VLAPolicy.load(policy_dir)
        mod = load_module(module, pol) if module is not None else None
        try:
            res = stages.run(f"evaluate {name}", lambda: evaluate_policy(pol, [t], states, p.eval_sets,
                                                                         progress=True))
        finally:
            if mod is not None:
                mod.detach()
        res["policy"] = res["planner"] = name
        write_eval(res, path)
        return res

    # 2. vanilla and its state diagnostic
    vanilla = evaluate("vanilla", None)
    diag = state_diagnostic(vanilla, int(p.train.get("rollouts", VLATrainConfig.rollouts)))
    plot_states(diag["states"], f"vanilla, {GOAL_TASKS[t].instruction}: per evaluation state ({p.eval_states} "
                f"states x {p.eval_sets} trials), ICC {diag['variance']['icc']:.2f}", out / "states_vanilla.png")

    # 3. the curriculum's diagnostic on training states
    cur_file = out / "curriculum" / "states.json"
    if not cur_file.exists():
        train_states = list(range(TRAIN_STATES_START, TRAIN_STATES_START + p.diag_states))
        stages.run("training-state diagnostic", lambda: write_state_diagnostic(
            VLAPolicy.load(policy_dir), t, train_states, p.diag_trials, 8, 1.0, out / "curriculum", progress=True))
    cur = json.loads(cur_file.read_text())

    # 4. GRPO rows
    base = VLATrainConfig(policy=str(policy_dir), tasks=GOAL_TASKS[t].name, steps=p.steps, save_every=5,
                          threads=threads, **p.train)
    rows = [row_summary("vanilla", vanilla, p.eval_sets)]
    trained: dict[str, dict[str, Any]] = {}
    skipped: dict[str, str] = {}
    for name, over in ROWS:
        kw = {k: v for k, v in over.items() if k not in ("curriculum", "warm")}
        if over.get("curriculum"):
            kw["curriculum"] = str(cur_file)
        if over.get("warm"):
            kw["bc_steps"] = p.warm_steps
        cfg = replace(base, **kw)
        run = out / "runs" / name
        if not (out / "evals" / f"{name}.json").exists():
            resume = (run / "last").exists()
            bar = _bar(cfg.steps, name)
            try:
                stages.run(f"train {name}", lambda: train_vla(cfg, run, resume=resume,
                                                                 progress=lambda s, m: bar.update(1) if bar else None))
            except RobosteerError as e:
                if "no state" not in str(e):
                    raise
                log(f"[prompt] {name} skipped: {e}")
                skipped[name] = f"{LABELS.get(name, name)}: {e}"
                continue
            finally:
                if bar is not None:
                    bar.close()
        res = evaluate(name, run / "last")
        row = row_summary(name, res, p.eval_sets)
        c = compare_files(out / "evals" / "vanilla.json", out / "evals" / f"{name}.json")
        row["paired"] = {"n": c["n"], "only_vanilla": c["only_a"], "only_row": c["only_b"],
                         "difference": -c["difference"], "p_mcnemar": c["p_mcnemar"]}
        row["train"] = train_summary(run)
        row["config"] = {k: getattr(cfg, k) for k in ("module", "group_by", "k", "rollouts", "per_state", "steps",
                                                     "lr", "temperature", "bc_steps", "curriculum_min")}
        trained[name] = row["train"]
        rows.append(row)

    gn = {n: r["grad_norm_median"] for n, r in trained.items()}
    ratio = (gn.get("soft_prompt-batch", 0.0) / gn["prefix-batch"]) if gn.get("prefix-batch") else None
    study = {"paper": PAPER, "preset": p.name, "preset_config": asdict(p), "command": command,
             "task": GOAL_TASKS[t].name, "instruction": GOAL_TASKS[t].instruction,
             "bc": {k: bc_info.get(k) for k in ("final_loss", "heldout_nll_per_dim", "train_seconds", "eval", "rows",
                                                "parameters")},
             "diagnostic_eval": {k: diag[k] for k in ("variance", "batch_spread", "state_min", "state_max")},
             "diagnostic_train": {"rate": cur["rate"], "variance": cur["variance"], "state_min": cur["state_min"],
                                  "state_max": cur["state_max"],
                                  "curriculum_states": sum(r["rate"] >= base.curriculum_min for r in cur["states"])},
             "rows": rows, "skipped": skipped, "grad_norm_ratio_soft_over_prefix": ratio,
             "stage_seconds": stages.times, "stage_seconds_total": stages.total, "wall_s": stages.wall_total}
    (out / "study.json").write_text(json.dumps(study, indent=1) + "\n")
    write_prompt_report(out, study)
    return study


def _bar(total: int, name: str) -> Any:
    from robosteer.progress import Bar

    return Bar(total, f"grpo {name}", "step")


__all__ = ["LABELS", "PROMPT_PRESETS", "PromptPreset", "ROWS", "get_prompt_preset", "per_set_rates",
           "run_prompt_study"]
