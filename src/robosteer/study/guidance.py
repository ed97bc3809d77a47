"""The guidance study behind ``robosteer demo --study guidance``: one command, resumable stage by stage.

It asks the questions of "Lightweight Adaptation of Pretrained Robot Manipulation Systems", section 3, on the
embedded default (MemTable-Goal and a video planner trained here): nothing in the frozen planner changes but
its sampler.

1. the video planner (``robosteer video train``; reused when the study is rerun);
2. the choice of (lambda, rho) for bidirectional DDIM with the goal embedding, on *training* states no video
   was recorded from (the paper swept on its evaluation trials; choosing on held-out states keeps the
   reported rows free of that selection);
3. table 1 (No-Replan): plain DDIM; the goal embedding in the forward pass only; bidirectional without the
   goal embedding; bidirectional with it (the chosen setting); ViBiD with the goal embedding;
4. table 2 (Full, replanning on stalls): plain DDIM; bidirectional without the embedding at lambda 0.5;
   with it at lambda 0.5 ("initial"); with it at the chosen setting ("opt");
5. table 3: bidirectional without the embedding at rho = 1 for each lambda, and lambda = 1 (plain DDIM);
6. every row on the same evaluation episodes (tasks x states x trials, the same sampler noise), each paired
   with plain DDIM of its table by the exact McNemar test; beside them, the plan read from the goal frame
   itself with no video model (what a sampler can reach by copying the endpoint); ``report.md`` / ``report.html`` with the tables,
   the lambda curve, the selection heat map, a few generated videos beside their executed episodes, and
   ``study.json`` with every number.

Goal frames are the simulator's (``sim``: the scripted expert's last frame from the same state). The paper's
second source, an image model prompted for the goal, is not reachable here; ``robosteer video eval --goal
generator:...`` takes one.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from robosteer.errors import RobosteerError

PAPER = "Lightweight Adaptation of Pretrained Robot Manipulation Systems"
SELECT_START = 200_000  # selection states: training states far beyond any recorded video's


@dataclass(frozen=True)
class GuidancePreset:
    name: str
    video_preset: str  # robosteer.diffusion.config.VIDEO_PRESETS
    video: dict[str, Any] = field(default_factory=dict)  # VideoTrainConfig overrides
    tasks: tuple[str, ...] = ("press_button", "blue_on_pad", "green_in_bin", "press_then_bin_red")
    eval_states: int = 25  # evaluation states per task (0..n-1)
    trials: int = 1  # sampler-noise trials per state (seed set j = trial j of every state)
    select_states: int = 10  # training states per task for the (lambda, rho) choice
    select_lambdas: tuple[float, ...] = (0.3, 0.5, 0.7, 0.9)
    select_rhos: tuple[float, ...] = (0.0, 1.0)
    curve_lambdas: tuple[float, ...] = (0.1, 0.3, 0.5, 0.7, 0.9)
    steps: int = 10  # DDIM sampling steps
    vibid_scale: float = 1.5  # ViBiD's guidance scale on both conditions
    showcase: int = 3  # episodes shown with their videos in the report
    chains: int = 30  # evaluation chains of up to five tasks (avg_seq_len; 0: none)


GUIDANCE_PRESETS: dict[str, GuidancePreset] = {
    # a smoke run of every stage (at most ~3 minutes on 2 cores): the model is untrained, nothing is decided
    "quick": GuidancePreset("quick", "quick", {"tasks": "press_button,blue_on_pad", "episodes_per_task": 4,
                                               "steps": 20, "val_episodes": 1},
                            tasks=("press_button", "blue_on_pad"), eval_states=3, trials=1, select_states=2,
                            select_lambdas=(0.5,), select_rhos=(0.0, 1.0), curve_lambdas=(0.5,), steps=2, showcase=1,
                            chains=0),
    # the study at this machine's scale (at most ~30 minutes on 2 cores, the model's training included)
    "default": GuidancePreset("default", "default"),
}

LABELS = {
    "nr-ddim": "plain DDIM, NR (the frozen planner)",
    "nr-goal-forward": "goal embedding, forward pass only",
    "nr-bidir": "bidirectional, no goal embedding",
    "nr-bidir-goal": "bidirectional + goal embedding (chosen lambda, rho)",
    "nr-vibid-goal": "ViBiD + goal embedding",
    "goal-alone": "reference: the plan read from the goal frame itself (no video model)",
    "full-ddim": "plain DDIM, Full (replanning)",
    "full-bidir": "bidirectional, no goal embedding, lambda 0.5",
    "full-bidir-goal-initial": "bidirectional + goal embedding, lambda 0.5 (initial)",
    "full-bidir-goal-opt": "bidirectional + goal embedding, chosen lambda, rho (opt)",
    "chains-ddim": "plain DDIM",
    "chains-bidir-goal": "bidirectional + goal embedding (chosen lambda, rho)",
    "chains-vibid-goal": "ViBiD + goal embedding",
}


def get_guidance_preset(name: str) -> GuidancePreset:
    if name not in GUIDANCE_PRESETS:
        from robosteer.registry import did_you_mean

        raise RobosteerError(f"unknown guidance-study preset {name!r}{did_you_mean(name, list(GUIDANCE_PRESETS))}; "
                             f"choose {' | '.join(GUIDANCE_PRESETS)}")
    return GUIDANCE_PRESETS[name]


def _outcomes(res: dict[str, Any]) -> dict[str, bool]:
    return {f"{t['task']}/{e['seed']}": bool(e["success"]) for t in res["tasks"] for e in t["per_episode"]}


def row_summary(name: str, res: dict[str, Any], trials: int, base: dict[str, Any] | None) -> dict[str, Any]:
    """A row: success per seed set (trial), pooled Wilson interval, per-task success, paired test vs ``base``."""
    from robosteer.eval.stats import mean_std, paired

    oc = _outcomes(res)
    per_set = []
    for j in range(trials):
        oks = [v for k, v in oc.items() if k.endswith(f"/{j}")]
        per_set.append(float(np.mean(oks)) if oks else 0.0)
    m, sd = mean_std(per_set)
    row = {"name": name, "label": LABELS.get(name, name), "sampler": res["sampler"], "replan": res["replan"],
           "successes": res["successes"], "episodes": res["episodes"], "success_mean": m, "success_std": sd,
           "per_set": per_set, "pooled": res["success"], "pooled_ci95": res["ci95"],
           "valid_episodes": res["valid_episodes"],
           "per_task": {t["task"]: {"success": t["success"], "ci95": t["ci95"], "valid": t["valid_episodes"],
                                    "episodes": t["episodes"], "mean_videos": t["mean_videos"]} for t in res["tasks"]},
           "seconds": res["seconds"]}
    if base is not None:
        p = paired(oc, _outcomes(base))
        row["paired"] = {"n": p["n"], "only_base": p["only_b"], "only_row": p["only_a"],
                         "difference": p["difference"], "p_mcnemar": p["p_mcnemar"]}
    return row


def run_guidance_study(preset: str | GuidancePreset, out: str | Path, log: Callable[[str], None] = print,
                       threads: int = 0, command: str = "") -> dict[str, Any]:
    """Run (or resume) the guidance study into ``out``; returns what ``study.json`` holds."""
    import torch

    from robosteer.diffusion.config import video_preset
    from robosteer.diffusion.evaluate import evaluate_video, write_eval
    from robosteer.diffusion.model import VideoPlanner
    from robosteer.diffusion.sample import SamplerSpec
    from robosteer.diffusion.sweep import best_cell, plot_sweep, run_sweep, write_sweep
    from robosteer.diffusion.train import train_video
    from robosteer.envs.memtable.goal import GOAL_TASKS, TRAIN_STATES_START, task_id
    from robosteer.runs import train_or_resume
    from robosteer.study.guidance_report import write_guidance_report
    from robosteer.study.stages import StageLedger

    p = get_guidance_preset(preset) if isinstance(preset, str) else preset
    tasks = [task_id(t) for t in p.tasks]
    if not 1 <= p.eval_states <= 50:
        raise RobosteerError(f"eval_states must be in 1..50, got {p.eval_states}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if threads:
        torch.set_num_threads(threads)
    stages = StageLedger(log, out / "stages.json", tag="guidance")

    # 1. the video planner
    vcfg = video_preset(p.video_preset, **{**p.video, "threads": threads})
    vrun = out / "video"
    if not (vrun / "samples.png").exists():
        stages.run("train the video planner", lambda: train_or_resume(
            lambda c, r, resume=False: train_video(c, r, resume=resume, show_collect=True), vcfg, vrun, vcfg.steps))
    model = VideoPlanner.load((vrun / "last").resolve())
    missing = [GOAL_TASKS[t].name for t in tasks if GOAL_TASKS[t].instruction not in model.spec.instructions]
    if missing:
        raise RobosteerError(f"the study's video model was not trained on {', '.join(missing)}")
    states = list(range(p.eval_states))
    steps = p.steps

    # 2. the (lambda, rho) choice on training states
    sel_file = out / "selection" / "sweep.json"
    if not sel_file.exists():
        sel_states = list(range(TRAIN_STATES_START + SELECT_START, TRAIN_STATES_START + SELECT_START + p.select_states))

        def select() -> None:
            sw = run_sweep(model, tasks, sel_states, goal="sim", goal_embed=True, lambdas=p.select_lambdas,
                           rhos=p.select_rhos, steps=steps, selection=True)
            write_sweep(sw, out / "selection")
            plot_sweep(sw, out / "selection", rho_curve=p.select_rhos[-1])

        stages.run("choose lambda and rho (training states)", select)
    selection = json.loads(sel_file.read_text())
    chosen = best_cell(selection)
    lam, rho = float(chosen["lam"]), float(chosen["rho"])

    def evaluate(name: str, spec: SamplerSpec, goal: str, replan: str) -> dict[str, Any]:
        path = out / "evals" / f"{name}.json"
        if path.exists():
            return json.loads(path.read_text())
        record = set(range(p.showcase)) if name in ("nr-ddim", "nr-bidir-goal") else None
        res = stages.run(f"evaluate {name}", lambda: evaluate_video(model, tasks, states, spec, goal=goal,
                                                                     replan=replan, progress=True, trials=p.trials,
                                                                     record=record, goal_only=name == "goal-alone"))
        rec = res.pop("recorded", None)
        if rec:
            _save_showcase(out / "showcase" / name, rec)
        res["planner"] = name
        path.parent.mkdir(parents=True, exist_ok=True)
        write_eval(res, path)
        return res

    S = SamplerSpec
    plan = {
        "nr-ddim": (S("ddim", steps=steps), "none", "none"),
        "nr-goal-forward": (S("ddim", goal_embed="forward", steps=steps), "sim", "none"),
        "nr-bidir": (S("bidir", lam=lam, rho=rho, steps=steps), "sim", "none"),
        "nr-bidir-goal": (S("bidir", lam=lam, rho=rho, goal_embed="backward", steps=steps), "sim", "none"),
        "nr-vibid-goal": (S("vibid", goal_embed="backward", cfg_scale=p.vibid_scale, cfg_scale_flip=p.vibid_scale,
                            steps=steps), "sim", "none"),
        "goal-alone": (S("ddim", steps=steps), "sim", "none"),
        "full-ddim": (S("ddim", steps=steps), "none", "full"),
        "full-bidir": (S("bidir", lam=0.5, rho=1.0, steps=steps), "sim", "full"),
        "full-bidir-goal-initial": (S("bidir", lam=0.5, rho=1.0, goal_embed="backward", steps=steps), "sim", "full"),
        "full-bidir-goal-opt": (S("bidir", lam=lam, rho=rho, goal_embed="backward", steps=steps), "sim", "full"),
    }
    results = {name: evaluate(name, *args) for name, args in plan.items()}
    curve = {}
    for lv in p.curve_lambdas:
        name = f"curve-lam{lv:g}"
        curve[lv] = evaluate(name, S("bidir", lam=lv, rho=1.0, steps=steps), "sim", "none")

    chain_rows = []
    if p.chains:
        from robosteer.diffusion.evaluate import evaluate_chains
        from robosteer.eval.stats import paired

        def chain_eval(name: str, spec: SamplerSpec) -> dict[str, Any]:
            path = out / "evals" / f"{name}.json"
            if path.exists():
                return json.loads(path.read_text())
            res = stages.run(f"evaluate {name}", lambda: evaluate_chains(model, p.chains, spec, goal="sim",
                                                                          progress=True))
            write_eval(res, path)
            return res

        cres = {"chains-ddim": chain_eval("chains-ddim", plan["nr-ddim"][0]),
                "chains-bidir-goal": chain_eval("chains-bidir-goal", plan["nr-bidir-goal"][0]),
                "chains-vibid-goal": chain_eval("chains-vibid-goal", plan["nr-vibid-goal"][0])}
        base_c = cres["chains-ddim"]
        for name, r in cres.items():
            row = {"name": name, "label": LABELS.get(name, name), "avg_seq_len": r["avg_seq_len"],
                   "avg_seq_len_ci95": r["avg_seq_len_ci95"], "at_least": r["at_least"], "chains": r["chains"]}
            if name != "chains-ddim":
                pr = paired(_outcomes(r), _outcomes(base_c))
                row["paired_full_chain"] = {"only_base": pr["only_b"], "only_row": pr["only_a"],
                                            "p_mcnemar": pr["p_mcnemar"]}
                done = {e["seed"]: e["completed"] for e in r["tasks"][0]["per_episode"]}
                base_done = {e["seed"]: e["completed"] for e in base_c["tasks"][0]["per_episode"]}
                d = [done[k] - base_done[k] for k in done if k in base_done]
                row["mean_difference"] = float(np.mean(d)) if d else 0.0
            chain_rows.append(row)
    t1 = [row_summary(n, results[n], p.trials, None if n == "nr-ddim" else results["nr-ddim"])
          for n in ("nr-ddim", "nr-goal-forward", "nr-bidir", "nr-bidir-goal", "nr-vibid-goal", "goal-alone")]
    t2 = [row_summary(n, results[n], p.trials, None if n == "full-ddim" else results["full-ddim"])
          for n in ("full-ddim", "full-bidir", "full-bidir-goal-initial", "full-bidir-goal-opt")]
    t3 = [row_summary(f"lambda {lv:g}", curve[lv], p.trials, results["nr-ddim"]) for lv in p.curve_lambdas]
    t3.append(row_summary("lambda 1 (plain DDIM)", results["nr-ddim"], p.trials, None))
    from robosteer.eval.stats import paired

    def vs(a: str, b: str) -> dict[str, Any]:
        r = paired(_outcomes(results[a]), _outcomes(results[b]))
        return {"a": a, "b": b, "n": r["n"], "difference": r["difference"], "only_a": r["only_a"],
                "only_b": r["only_b"], "p_mcnemar": r["p_mcnemar"]}

    vinfo = json.loads((vrun / "config.json").read_text())
    vmetrics = [json.loads(x) for x in (vrun / "metrics.jsonl").read_text().splitlines() if x.strip()]
    train_s = float(sum(m.get("time/step_s", 0.0) for m in vmetrics))
    study = {"paper": PAPER, "preset": p.name, "preset_config": asdict(p), "command": command,
             "tasks": [GOAL_TASKS[t].name for t in tasks], "instructions": [GOAL_TASKS[t].instruction for t in tasks],
             "video": {"config": vinfo, "final_v_loss": vmetrics[-1].get("loss/v") if vmetrics else None,
                       "val_v_loss": next((m["eval/v_loss"] for m in reversed(vmetrics) if "eval/v_loss" in m), None),
                       "align_acc": vmetrics[-1].get("train/align_acc") if vmetrics else None,
                       "parameters": int(sum(x.numel() for x in model.parameters())), "train_step_seconds": train_s},
             "selection": {"chosen": chosen, "ddim": selection["ddim"], "cells": selection["cells"],
                           "states": selection["states"]},
             "table1": t1, "table2": t2, "table3": t3, "chains": chain_rows,
             "findings": {"goal_vs_forward_only": vs("nr-bidir-goal", "nr-goal-forward"),
                          "bidir_vs_goal_alone": vs("nr-bidir-goal", "goal-alone"),
                          "goal_vs_backward_only": vs("nr-bidir-goal", "nr-bidir"),
                          "backward_only_vs_ddim": [{"lam": lv, **{k: v for k, v in
                                                                   row_summary("", curve[lv], p.trials,
                                                                               results["nr-ddim"])["paired"].items()}}
                                                    for lv in p.curve_lambdas]},
             "stage_seconds": stages.times, "stage_seconds_total": stages.total, "wall_s": stages.wall_total}
    (out / "study.json").write_text(json.dumps(study, indent=1) + "\n")
    write_guidance_report(out, study)
    return study


def _save_showcase(folder: Path, recorded: dict[int, dict[str, Any]]) -> None:
    """Per recorded episode a PNG strip: the goal frame, each generated video, the executed episode."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    meta = []
    for i, r in sorted(recorded.items()):
        frames = r["frames"]
        s = frames.shape[1]
        gap = np.full((s, 2, 3), 255, np.uint8)
        rows = []
        for v in r["generated"]:
            rows.append(np.concatenate([frames[0], gap, *v], 1))
        pick = frames[np.linspace(0, len(frames) - 1, min(8, len(frames))).round().astype(int)]
        rows.append(np.concatenate([*pick], 1))
        width = max(x.shape[1] for x in rows)
        rows = [np.pad(x, ((0, 2), (0, width - x.shape[1]), (0, 0)), constant_values=255) for x in rows]
        sheet = np.concatenate(rows, 0)
        if r.get("goal") is not None:
            sheet = np.concatenate([np.pad(r["goal"], ((0, sheet.shape[0] - s), (0, 2), (0, 0)), constant_values=255),
                                    sheet], 1)
        name = f"episode{i}.png"
        Image.fromarray(sheet).resize((sheet.shape[1] * 3, sheet.shape[0] * 3), Image.NEAREST).save(folder / name)
        meta.append({"file": name, "task": r["task"], "seed": r["seed"], "success": bool(r["success"]),
                     "plans": r["plans"]})
    (folder / "episodes.json").write_text(json.dumps(meta, indent=1) + "\n")


__all__ = ["GUIDANCE_PRESETS", "GuidancePreset", "LABELS", "get_guidance_preset", "row_summary",
           "run_guidance_study"]
