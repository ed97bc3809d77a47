"""The prompt-steering study's page (``report.md`` / ``report.html``) and its plots, from ``study.json`` and the
GRPO run folders; built with the generic page parts of :mod:`robosteer.study.report`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from robosteer.study.report import (Section, faded_rollouts, md_table, plot_success, provenance_section,
                                    write_page)


def rows_table_md(rows: list[dict[str, Any]]) -> str:
    out = []
    for r in rows:
        pr, tr = r.get("paired"), r.get("train")
        out.append([r["label"], f"{r['success_mean']:.3f} ± {r['success_std']:.3f}",
                    f"[{r['pooled_ci95'][0]:.3f}, {r['pooled_ci95'][1]:.3f}]", f"{r['successes']} / {r['episodes']}",
                    f"{pr['difference']:+.3f}" if pr else "", f"{pr['only_vanilla']} / {pr['only_row']}" if pr else "",
                    f"{pr['p_mcnemar']:.3g}" if pr else "",
                    f"{tr['parameters']:,}" if tr else "", f"{tr['optimizer_steps']} / {tr['steps']}" if tr else "",
                    f"{tr['grad_norm_median']:.3g}" if tr else ""])
    return md_table(["row", "success (mean ± std over seed sets)", "pooled 95% CI (Wilson)", "successes",
                     "difference vs vanilla", "only vanilla / only row", "McNemar p", "trained parameters",
                     "optimizer steps / steps", "median grad norm"], out)


def _metrics(run: Path) -> list[dict[str, Any]]:
    from robosteer.vla.trainer import read_metrics

    return [m for m in read_metrics(run) if m["step"] > 0]


def plot_training(runs: dict[str, Path], path: Path) -> Path | None:
    """Training success per step (each drawn rollout faded) and the gradient norm per optimizer step (log
    scale: the paper's figure 8 compares the two modules' norms)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = {k: _metrics(v) for k, v in runs.items()}
    data = {k: v for k, v in data.items() if v}
    if not data:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    jitter = np.random.default_rng(0)
    for c, (name, ms) in zip(colors, data.items()):
        steps = [m["step"] for m in ms]
        for m in ms:
            faded_rollouts(axes[0], m["step"], [x for g in m.get("rewards", []) for x in g], c, jitter, 0.3, 0.02)
        axes[0].plot(steps, [m["train_success"] for m in ms], color=c, lw=1.6, label=name)
        st = [(m["step"], m["grad_norm"]) for m in ms if m.get("optimizer_stepped") and m["grad_norm"] > 0]
        if st:
            axes[1].plot(*zip(*st), "o-", ms=3, color=c, lw=1.2, label=name)
    axes[0].set(xlabel="GRPO step", ylabel="success of the step's first draw", ylim=(-0.05, 1.05),
                title="training success (kept rollouts' rewards faded)")
    axes[1].set(xlabel="GRPO step", ylabel="gradient norm (before clipping)", yscale="log",
                title="gradient norm per optimizer step")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_prompt_report(out: Path, study: dict[str, Any]) -> None:
    rows = study["rows"]
    p = study["preset_config"]
    runs = {r["name"]: out / "runs" / r["name"] for r in rows if r["name"] != "vanilla"}
    de, dt = study["diagnostic_eval"], study["diagnostic_train"]
    bs = de["batch_spread"]
    intro = [f"Command: `{study['command'] or 'robosteer demo --study prompt'}` (preset `{study['preset']}`, "
             f"wall time {study['wall_s'] / 60:.1f} min).",
             f"Questions of \"{study['paper']}\", section 4, on MemTable-Goal with the behaviour-cloned tiny VLA. "
             f"Task `{study['task']}` (\"{study['instruction']}\"): GRPO trains on training states only; every row "
             f"is evaluated on evaluation states 0-{p['eval_states'] - 1}, {p['eval_sets']} seed sets (set j is "
             f"trial j of every state, sampled at temperature 1), the same episodes for every row, so each row is "
             f"paired with vanilla by the exact McNemar test. Each row ran {p['steps']} GRPO steps."]
    ratio = study.get("grad_norm_ratio_soft_over_prefix")
    sections = [
        Section("Rows against vanilla", [
            "Difference = row minus vanilla over the paired episodes; `only vanilla / only row` are the discordant "
            "pairs the McNemar test reads.",
            (f"Median gradient norm, soft prompt over prefix (both grouped by batch): {ratio:.3g}x."
             if ratio is not None else ""),
            *[f"Not run: {v}." for v in study.get("skipped", {}).values()]],
            rows_table_md(rows),
            [("success per row", plot_success(rows, out / "rows.png", f"{study['task']}: success on evaluation states",
                                              baselines=("vanilla",), ylabel="success on evaluation states"))]),
        Section("Initial-state variance (section 4.3.2)", [
            f"Vanilla on the evaluation states: per-state success from {de['state_min']:.2f} to "
            f"{de['state_max']:.2f}; the initial state explains {de['variance']['icc']:.2f} of the reward variance "
            f"(intraclass correlation). A batch of {bs.get('n_rollouts', 8)} rollouts on random states has success "
            f"with standard deviation {bs.get('std', 0):.3f} by the draw of states alone "
            f"(5-95%: {bs.get('p05', 0):.2f}-{bs.get('p95', 0):.2f}).",
            f"Training states (the curriculum's diagnostic): success {dt['rate']:.3f}, per state "
            f"{dt['state_min']:.2f}-{dt['state_max']:.2f}, ICC {dt['variance']['icc']:.2f}; "
            f"{dt['curriculum_states']} states reach the curriculum's threshold."], "",
            [("per-state success of vanilla", out / "states_vanilla.png"),
             ("training states of the curriculum", out / "curriculum" / "states.png")]),
    ]
    fig = plot_training(runs, out / "training.png")
    if fig is not None:
        sections.append(Section("GRPO training (figures 7 and 8)", [
            "Left: success of each step's first draw of rollouts, every kept rollout's reward faded. Right: "
            "gradient norm before clipping at each optimizer step (steps whose groups all had equal rewards take "
            "none)."], "", [("training curves and gradient norms", fig)]))
    bc = study["bc"]
    if bc.get("eval"):
        sections.append(Section("The frozen policy (table 5's layout)", [
            f"Behaviour cloning: final loss {bc['final_loss']:.3f}, held-out NLL per action dimension "
            f"{', '.join(f'{x:.2f}' for x in bc['heldout_nll_per_dim'])} nats; suite success "
            f"{bc['eval']['rate']:.3f}."], md_table(["task", "success"], [[k, f"{v:.2f}"] for k, v in
                                                                           bc["eval"]["per_task"].items()])))
    sections.append(Section("Stage timings", [], md_table(
        ["stage", "seconds, all runs"], [[k, f"{v:.0f}"] for k, v in study["stage_seconds_total"].items()])))
    prov = provenance_section(out)
    if prov is not None:
        sections.append(prov)
    write_page(out, f"Prompt steering of a frozen VLA: {study['task']}", intro, sections)


__all__ = ["plot_training", "rows_table_md", "write_prompt_report"]
