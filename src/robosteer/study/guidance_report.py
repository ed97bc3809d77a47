"""The guidance study's page (``report.md`` / ``report.html``) and plots, from ``study.json``; built with the
generic page parts of :mod:`robosteer.study.report`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from robosteer.study.report import Section, md_table, plot_success, provenance_section, write_page


def _ci(c: list[float]) -> str:
    return f"[{c[0]:.3f}, {c[1]:.3f}]"


def table_md(rows: list[dict[str, Any]], tasks: list[str], base: str) -> str:
    out = []
    for r in rows:
        pr = r.get("paired")
        out.append([r["label"], f"{r['success_mean']:.3f} ± {r['success_std']:.3f}", _ci(r["pooled_ci95"]),
                    *[f"{r['per_task'][t]['success']:.2f}" for t in tasks],
                    f"{r['valid_episodes']} / {r['episodes']}",
                    f"{pr['difference']:+.3f}" if pr else "", f"{pr['only_base']} / {pr['only_row']}" if pr else "",
                    f"{pr['p_mcnemar']:.3g}" if pr else ""])
    return md_table(["row", "success (mean ± std over seed sets)", "pooled 95% CI", *tasks, "valid plans / episodes",
                     f"vs {base}", f"only {base} / only row", "McNemar p"], out)


def _verdicts(study: dict[str, Any]) -> list[str]:
    f = study["findings"]
    t1 = {r["name"]: r for r in study["table1"]}
    lines = []
    harm = [b for b in f["backward_only_vs_ddim"] if b["difference"] < 0]
    sig = [b for b in harm if b["p_mcnemar"] < 0.05]
    lines.append(f"\"The backward pass alone is harmful at every lambda\": bidirectional without the goal embedding "
                 f"is below plain DDIM at {len(harm)} of {len(f['backward_only_vs_ddim'])} lambdas ({len(sig)} with "
                 f"paired p < 0.05): " + ", ".join(f"lambda {b['lam']:g} {b['difference']:+.3f} (p {b['p_mcnemar']:.2g})"
                                                  for b in f["backward_only_vs_ddim"]) + ".")
    a, b = f["goal_vs_backward_only"], f["goal_vs_forward_only"]
    lines.append(f"\"Backward + goal embedding beats either alone\": against the backward pass alone "
                 f"{a['difference']:+.3f} (p {a['p_mcnemar']:.2g}); against the goal embedding in the forward pass "
                 f"only {b['difference']:+.3f} (p {b['p_mcnemar']:.2g}).")
    g = f.get("bidir_vs_goal_alone")
    if g:
        lines.append(f"Where the gain comes from: bidirectional + goal embedding and the plan read from the goal frame "
                     f"alone (no video model) agree on {g['n'] - g['only_a'] - g['only_b']} of {g['n']} episodes "
                     f"({g['difference']:+.3f}, p {g['p_mcnemar']:.2g}). The backward pass takes the goal frame as "
                     "its condition frame, and the plan reads the video's last frame, so the sampler's gain here is "
                     "the goal frame's endpoint carried into the video.")
    base, best = t1["nr-ddim"], t1["nr-bidir-goal"]
    per = [f"{t} {best['per_task'][t]['success'] - base['per_task'][t]['success']:+.2f}" for t in study["tasks"]]
    lines.append("\"NR gains concentrate on tasks with clear spatial endpoints\": per task, bidirectional + goal "
                 "embedding minus plain DDIM: " + ", ".join(per) + " (press_button has no object to move: the "
                 "video decides only whether to press).")
    return lines


def write_guidance_report(out: Path, study: dict[str, Any]) -> None:
    p = study["preset_config"]
    tasks = study["tasks"]
    v = study["video"]
    ch = study["selection"]["chosen"]
    intro = [f"Command: `{study['command'] or 'robosteer demo --study guidance'}` (preset `{study['preset']}`, "
             f"wall time {study['wall_s'] / 60:.1f} min).",
             f"Questions of \"{study['paper']}\", section 3, on MemTable-Goal with a video planner trained here "
             f"({v['parameters']:,} parameters, {v['config']['steps']} steps, {v.get('train_step_seconds', 0) / 60:.1f} min "
             f"of optimizer steps; final v-loss "
             f"{v['final_v_loss'] or 0:.4f}, held-out {v['val_v_loss'] or 0:.4f}). Only the sampler changes between "
             f"rows. Tasks: {', '.join(tasks)}; evaluation states 0-{p['eval_states'] - 1} x {p['trials']} "
             f"sampler-noise trials (seed set j = trial j), the same episodes and initial noise for every row, so "
             f"each row pairs with plain DDIM of its table (exact McNemar). Goal frames: the scripted expert's last "
             f"frame from the same state (`sim`); the paper's image-model goals are not reachable here.",
             f"Lambda and rho chosen on training states {study['selection']['states'][0]}-"
             f"{study['selection']['states'][-1]} (never evaluated on): lambda {ch['lam']:g}, rho {ch['rho']:g} "
             f"({ch['success']:.3f} there, plain DDIM {study['selection']['ddim']['success']:.3f})."]
    sections = [
        Section("Findings of the paper, tested", _verdicts(study)),
        Section("Table 1: No-Replan", ["One video from the first frame per episode."],
                table_md(study["table1"], tasks, "plain DDIM NR"),
                [("Table 1 rows", plot_success(study["table1"], out / "table1.png", "No-Replan",
                                               baselines=("nr-ddim",), ylabel="success"))]),
        Section("Table 2: Full (replanning)", ["A new video whenever the plan is spent or the arm stalls for 15 "
                                               "steps, at most 5 times."],
                table_md(study["table2"], tasks, "plain DDIM Full"),
                [("Table 2 rows", plot_success(study["table2"], out / "table2.png", "Full",
                                               baselines=("full-ddim",), ylabel="success"))]),
    ]
    from robosteer.diffusion.sweep import plot_lambda

    t3 = study["table3"]
    pts = [(float(r["name"].split()[1]), r["pooled"], r["pooled_ci95"]) for r in t3[:-1]]
    ddim = {"success": t3[-1]["pooled"], "ci95": t3[-1]["pooled_ci95"]}
    fig3 = plot_lambda(pts, ddim, out / "lambda.png", "NR, sim goal, no goal embedding, rho = 1")
    sections.append(Section("Table 3: the blend weight (figure 3)", [
        "Bidirectional DDIM without the goal embedding, rho = 1, against lambda; lambda = 1 is plain DDIM."],
        md_table(["lambda", "success", "95% CI", "vs plain DDIM", "McNemar p"],
                 [[r["name"].replace("lambda ", ""), f"{r['pooled']:.3f}", _ci(r["pooled_ci95"]),
                   f"{r['paired']['difference']:+.3f}" if r.get("paired") else "",
                   f"{r['paired']['p_mcnemar']:.3g}" if r.get("paired") else ""] for r in t3]),
        [("success against lambda", fig3)]))
    if study.get("chains"):
        L = max(len(r["at_least"]) for r in study["chains"])
        sections.append(Section("Chains of tasks (CALVIN's avg_seq_len)", [
            f"{study['chains'][0]['chains']} evaluation chains of up to five MemTable-Goal tasks in one scene, one "
            "video per task (No-Replan), a goal frame per task from the expert's run; a chain stops at the first "
            "task not done within its budget. CALVIN itself does not install here. The paired test counts the "
            "chains completed in full."],
            md_table(["row", "avg_seq_len", "95% CI", *[f">= {k} tasks" for k in range(1, L + 1)],
                      "mean difference vs plain DDIM", "full chains: only DDIM / only row", "McNemar p"],
                     [[r["label"], f"{r['avg_seq_len']:.3f}", _ci(r["avg_seq_len_ci95"]),
                       *[f"{a['share']:.2f}" for a in r["at_least"]],
                       f"{r['mean_difference']:+.3f}" if "mean_difference" in r else "",
                       (f"{r['paired_full_chain']['only_base']} / {r['paired_full_chain']['only_row']}"
                        if "paired_full_chain" in r else ""),
                       f"{r['paired_full_chain']['p_mcnemar']:.3g}" if "paired_full_chain" in r else ""]
                      for r in study["chains"]])))
    sel = out / "selection" / "heatmap.png"
    if sel.exists():
        sections.append(Section("Choosing lambda and rho", [
            "Bidirectional + goal embedding over the grid, on training states; the chosen cell is the best (ties: "
            "the larger lambda)."], "", [("success on training states", sel)]))
    figs = []
    for name in ("nr-ddim", "nr-bidir-goal"):
        meta = out / "showcase" / name / "episodes.json"
        if meta.exists():
            for e in json.loads(meta.read_text()):
                figs.append((f"{name}: {e['task']} state {e['seed']}, {'success' if e['success'] else 'failure'} "
                             f"({'; '.join(e['plans'])})", out / "showcase" / name / e["file"]))
    if figs:
        sections.append(Section("Generated videos beside the executed episodes", [
            "Each image: the goal frame (left, where the sampler uses one), then one row per generated video (the "
            "condition frame and the predicted frames), then the executed episode."], "", figs))
    samples = out / "video" / "samples.png"
    if samples.exists():
        sections.append(Section("The video planner", [
            "Held-out expert episodes: the first frame, the expert's next frames, the frames plain DDIM generates."],
            "", [("held-out samples", samples)]))
    sections.append(Section("Stage timings", [], md_table(
        ["stage", "seconds, all runs"], [[k, f"{v_:.0f}"] for k, v_ in study["stage_seconds_total"].items()])))
    prov = provenance_section(out)
    if prov is not None:
        sections.append(prov)
    write_page(out, "Inference-time guidance of a frozen video planner", intro, sections)


__all__ = ["table_md", "write_guidance_report"]
