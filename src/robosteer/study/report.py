"""A study's report: ``report.md`` and ``report.html`` built from one list of sections, each a heading, text,
a table and the figures that illustrate it (plots as PNG, episodes as animated WebP files beside the page).

Generic parts (:class:`Section`, the page writers, the condition / paired / funnel tables, the plots) serve any
study; :func:`write_report` composes the memory-planner study's page. The report reads presets and results
only: it never imports the runner.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robosteer.study.presets import LABELS, MEMORY_SEES, StudyPreset, condition_name, seeded

MEMORY_PAPER = "Memory-Augmented VLM Planners for Long-Horizon VLA Control via RL"


@dataclass
class Section:
    title: str
    text: list[str] = field(default_factory=list)  # paragraphs (markdown inline code allowed)
    table: str = ""  # a markdown table
    figures: list[tuple[str, Path]] = field(default_factory=list)  # (caption, file under the report folder)


# ---------------------------------------------------------------- tables


def _fmt(m: float, sd: float) -> str:
    return f"{m:.3f} ± {sd:.3f}"


def _p(p: float) -> str:
    return f"{p:.3f}" if p >= 0.001 else f"{p:.1e}"


def _ci(ci: list[float]) -> str:
    return f"[{ci[0]:.3f}, {ci[1]:.3f}]"


def md_table(header: list[str], rows: list[list[Any]]) -> str:
    """A markdown table (what every table of a report is made with)."""
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def conditions_table_md(rows: list[dict[str, Any]]) -> str:
    return md_table(["condition", "planner", "memory", "success (mean ± std over seed sets)", "pooled 95% CI (Wilson)",
                     "success over all episodes", "valid / episodes", "mean progress"],
                    [[r["name"], r["planner"], r["memory"], _fmt(r["success_mean"], r["success_std"]),
                      _ci(r["pooled_ci95"]), _fmt(r["success_all_mean"], r["success_all_std"]),
                      f"{r['valid_episodes']} / {r['episodes']}", f"{r['mean_progress']:.3f}"] for r in rows])


def ablation_table_md(rows: list[dict[str, Any]]) -> str:
    """Buffer condition against success, for the RL-trained planners (one row per condition: a training seed's
    standard run is its own row)."""
    return md_table(["condition", "buffer condition", "success (mean ± std)", "pooled 95% CI",
                     "what the planner sees"],
                    [[r["name"], LABELS.get(r["memory"], r["memory"]), _fmt(r["success_mean"], r["success_std"]),
                      _ci(r["pooled_ci95"]), MEMORY_SEES.get(r["memory"], "")]
                     for r in rows if r["name"].startswith("grpo")])


MEMORY_PAIRS = (("grpo", "sft", "does RL improve on its warm start?"),
                ("grpo-reset", "grpo", "is cross-pick persistence needed?"),
                ("grpo-no-fifo", "grpo", "is the recent window needed?"),
                ("sft", "memoryless", "does the trained memory beat the current frame alone?"))


def paired_md(rows: list[dict[str, Any]], pairs: tuple[tuple[str, str, str], ...] = MEMORY_PAIRS) -> str:
    """Paired comparisons on the same test seeds (success over all episodes; an invalid episode fails):
    discordant counts and the exact McNemar p-value. Empty when the rows hold no per-seed outcomes."""
    from robosteer.eval.stats import paired

    by = {r["name"]: r for r in rows}
    body = []
    for a, b, q in pairs:
        if a not in by or b not in by or not by[a].get("outcomes") or not by[b].get("outcomes"):
            continue
        r = paired(by[a]["outcomes"], by[b]["outcomes"])
        body.append([f"{a} vs {b}", q, r["n"], r["only_a"], r["only_b"], f"{r['difference']:+.3f}",
                     _p(r["p_mcnemar"])])
    return md_table(["comparison (A vs B)", "question", "seeds", "A only", "B only", "A - B", "exact McNemar p"],
                    body) if body else ""


def training_seed_summary(rows: list[dict[str, Any]], preset: StudyPreset) -> dict[str, Any]:
    """Each learned condition over the preset's training seeds (success over all test episodes: every seed's
    value, mean and std) and the paired comparisons of :data:`MEMORY_PAIRS` between learned conditions, each
    made within one training seed (GRPO against its own warm start)."""
    from robosteer.eval.stats import mean_std, paired

    learned = ["sft"] + [condition_name(m) for m in ("standard",) + tuple(preset.ablations)]
    by = {r["name"]: r for r in rows}
    out: dict[str, Any] = {"conditions": {}, "pairs": {}}
    for base in learned:
        vals = {ts: by[seeded(base, ts)]["pooled_success_all"] for ts in preset.train_seeds
                if seeded(base, ts) in by}
        if vals:
            m, sd = mean_std(list(vals.values()))
            out["conditions"][base] = {"per_seed": {str(k): v for k, v in vals.items()}, "mean": m,
                                       "std": sd if len(vals) > 1 else None}
    for a, b, _ in MEMORY_PAIRS:
        if a not in learned or b not in learned:
            continue
        per = {}
        for ts in preset.train_seeds:
            # with one shared warm start every training seed's GRPO is paired with that one SFT row
            ra, rb = (by.get(seeded(x, preset.train_seeds[0] if x == "sft" and preset.shared_sft else ts))
                      for x in (a, b))
            if ra and rb and ra.get("outcomes") and rb.get("outcomes"):
                per[str(ts)] = paired(ra["outcomes"], rb["outcomes"])
        if per:
            out["pairs"][f"{a} vs {b}"] = per
    return out


def funnel_md(rows: list[dict[str, Any]]) -> str:
    """Stages passed / reached per condition; a stage no episode of a condition reached reads ``-``."""
    stages = max((r["stage_funnel"] for r in rows), key=len)
    cells = [{f["stage"]: f"{f['passed']}/{f['reached']}" for f in r["stage_funnel"]} for r in rows]
    return md_table(["condition"] + [f"stage {f['stage']}: {f['verb']} ({f['driver']})" for f in stages],
                    [[r["name"]] + [c.get(f["stage"], "-") for f in stages] for r, c in zip(rows, cells)])


def _metrics(run: Path) -> list[dict[str, Any]]:
    p = run / "metrics.jsonl"
    if not p.exists():
        return []
    return [m for m in (json.loads(x) for x in p.read_text().splitlines() if x) if "reward_mean" in m]


def rl_table_md(runs: dict[str, Path]) -> str:
    body = []
    for name, run in runs.items():
        ms = _metrics(run)
        if not ms:
            continue
        mean = {k: np.mean([m[k] for m in ms]) for k in ("zero_variance_frac", "invalid_rate", "kl", "entropy",
                                                           "time_env_s", "time_generate_s", "time_learn_s")}
        body.append([name, len(ms), ms[-1]["cum_optimizer_steps"],
                     f"{sum(m['groups_kept'] for m in ms)} / {sum(m['groups_drawn'] for m in ms)}",
                     f"{ms[0]['reward_mean']:.3f} → {ms[-1]['reward_mean']:.3f}", f"{mean['zero_variance_frac']:.2f}",
                     f"{mean['invalid_rate']:.3f}", f"{mean['kl']:.4f}", f"{mean['entropy']:.3f}",
                     f"{mean['time_env_s']:.1f}s / {mean['time_generate_s']:.1f}s / {mean['time_learn_s']:.1f}s"])
    return md_table(["run", "steps", "optimizer steps", "groups kept / drawn", "reward first → last step",
                     "zero-variance groups", "invalid outputs", "mean KL", "mean entropy",
                     "step time (env / generate / learn)"], body)


def suite_table_md(rows: list[dict[str, Any]]) -> str:
    """Oracle and memoryless success on every task (held-out test seeds), with the gap memory has to close."""
    return md_table(["suite", "task", "oracle", "memoryless", "gap", "planner drives"],
                    [[r["suite"], r["task"], f"{r['oracle']['success']:.3f} {_ci(r['oracle']['ci95'])}",
                      f"{r['memoryless']['success']:.3f} {_ci(r['memoryless']['ci95'])}",
                      f"{r['oracle']['success'] - r['memoryless']['success']:+.3f}",
                      ", ".join(r["oracle"]["planner_stages"])] for r in rows])


def wall_text(study: dict[str, Any]) -> str:
    """``12.3 min``, or for a resumed study ``0.1 min in this run, 142.0 min over 3 runs``."""
    this = f"{study['wall_s'] / 60:.1f} min"
    n = study.get("invocations", 1)
    return this if n <= 1 else f"{this} in this run, {study['wall_s_total'] / 60:.1f} min over {n} runs"


def timings_section(study: dict[str, Any]) -> Section:
    """Seconds per stage; a resumed study also gets the sum over every run that worked on it (what the stage
    cost), beside this run's (near 0 for a stage it found done)."""
    if study.get("invocations", 1) <= 1:
        return Section("Stage timings", table=md_table(["stage", "seconds"], [[k, f"{v:.0f}"] for k, v in
                                                                              study["stage_seconds"].items()]))
    text = [f"Resumed: {study['invocations']} runs worked on this study. Time a killed run spent in a stage it did "
            f"not finish is not counted; a stage done outside `robosteer demo` (a copied folder) counts as 0."]
    return Section("Stage timings", text, md_table(
        ["stage", "seconds, all runs", "seconds, this run"],
        [[k, f"{v:.0f}", f"{study['stage_seconds'].get(k, 0.0):.0f}"] for k, v in study["stage_seconds_total"].items()]))


def provenance_section(out: Path) -> Section | None:
    """How each run folder under ``out`` was made (its ``run.json``): the commit, robosteer's and torch's
    versions, the device, the processes and threads, and the wall time over the invocations that worked on it."""
    from robosteer.runs import RUN_RECORD, read_record

    rows = []
    for rec in sorted(Path(out).rglob(RUN_RECORD)):
        inv = read_record(rec.parent)
        if not inv:
            continue
        last = inv[-1]
        git = last.get("git") or {}
        commit = (git.get("commit", "")[:10] + (" (dirty)" if git.get("dirty") else "")) if git else "no checkout"
        kinds = sorted({f"{i.get('world_size')} x {i.get('threads')}" for i in inv})
        rows.append([str(rec.parent.relative_to(out)), commit, last.get("robosteer", ""),
                     (last.get("libraries") or {}).get("torch", ""), last.get("device_name", ""),
                     ", ".join(kinds), str(len(inv)), f"{sum(float(i.get('wall_s', 0.0)) for i in inv) / 60:.1f}",
                     last.get("started", "")])
    if not rows:
        return None
    return Section("How the runs were made", [
        "From each run folder's `run.json` (one entry per invocation, with the full command line and library "
        "versions). Results are deterministic for one machine and thread count; a killed invocation has no wall "
        "time."], md_table(["run", "commit", "robosteer", "torch", "device", "processes x threads", "invocations",
                            "minutes", "last started"], rows))


# ---------------------------------------------------------------- plots and videos


def faded_rollouts(ax: Any, step: int, rewards: list[float], color: str, rng: np.random.Generator,
                   dx: float = 0.25, dy: float = 0.012) -> None:
    """One step's rollout rewards as faint dots, jittered (the rewards take few values, so they would stack)."""
    if len(rewards):
        ax.scatter(step + rng.uniform(-dx, dx, len(rewards)), np.asarray(rewards) + rng.uniform(-dy, dy, len(rewards)),
                   s=7, alpha=0.15, color=color, linewidths=0)


def plot_training(runs: dict[str, Path], path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = {k: _metrics(v) for k, v in runs.items()}
    data = {k: v for k, v in data.items() if v}
    if not data:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    jitter = np.random.default_rng(0)
    for c, (name, ms) in zip(colors, data.items()):
        steps = [m["step"] for m in ms]
        for m in ms:
            faded_rollouts(axes[0], m["step"], m["rewards"], c, jitter)
        axes[0].plot(steps, [m["reward_mean"] for m in ms], color=c, lw=2, label=name)
        axes[1].step(steps, [m["cum_optimizer_steps"] for m in ms], where="post", color=c, lw=2, label=name)
    axes[0].set(xlabel="training step", ylabel="episode reward (dense progress)", title="reward per step",
                ylim=(-0.03, 1.03))
    axes[1].set(xlabel="training step", ylabel="cumulative optimizer steps",
                title="optimizer steps (zero-variance steps skip)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_success(rows: list[dict[str, Any]], path: Path, title: str,
                 baselines: tuple[str, ...] = ("oracle", "memoryless", "none"),
                 ylabel: str = "success (over valid episodes)") -> Path:
    """Mean success per row with its standard deviation over seed sets and each set's value as a dot; the
    ``baselines`` rows in grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows)), 4))
    x = np.arange(len(rows))
    means = [r["success_mean"] for r in rows]
    stds = [r["success_std"] for r in rows]
    color = ["#999999" if r["name"] in baselines else "#3b75af" for r in rows]
    ax.bar(x, means, yerr=stds, capsize=4, color=color)
    for i, r in enumerate(rows):
        for v in r["per_set"]:
            ax.scatter(i, v, s=10, color="black", alpha=0.5, zorder=3)
    ax.set_xticks(x, [r["name"] for r in rows], rotation=20)
    ax.set(ylabel=ylabel, ylim=(0, 1.05), title=title)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def episode_video(out: Path, name: str, task: str, seeds: list[int], planner: str, memory: str = "standard"
                  ) -> list[tuple[str, Path]]:
    """Run ``planner`` greedily on ``seeds`` and write one animated WebP per episode under ``out/videos``."""
    from robosteer.eval.video import write_gif
    from robosteer.memory.window import MemoryMode
    from robosteer.planners import make_planner
    from robosteer.rollout import RolloutConfig, rollout

    res = rollout(task, seeds, make_planner(planner), RolloutConfig(memory=MemoryMode.parse(memory)),
                  keep_frames=True, record_every=4)
    vids = []
    for r in res:
        p = write_gif(r, out / "videos" / f"{name}-seed{r.seed}.webp", fps=15, hold_end=10)
        vids.append((f"{name}, seed {r.seed}: {'success' if r.success else r.reason}", p))
    return vids


# ---------------------------------------------------------------- pages


def _md(title: str, intro: list[str], sections: list[Section], out: Path) -> str:
    md = [f"# {title}", ""] + [x for t in intro for x in (t, "")]
    for s in sections:
        md += [f"## {s.title}", ""] + [x for t in s.text for x in (t, "")]
        if s.table:
            md += [s.table]
        md += [f"![{cap}]({p.relative_to(out)})" for cap, p in s.figures] + ([""] if s.figures else [])
    return "\n".join(md)


def _inline_md(text: str) -> str:
    parts = html.escape(text).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


def _table_html(md: str) -> str:
    rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in md.splitlines() if ln.strip()]
    head, body = rows[0], rows[2:]
    h = "".join(f"<th>{_inline_md(c)}</th>" for c in head)
    b = "".join("<tr>" + "".join(f"<td>{_inline_md(c)}</td>" for c in r) + "</tr>" for r in body)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{b}</tbody></table>"


def _html(title: str, intro: list[str], sections: list[Section], out: Path) -> str:
    parts = [f"<h1>{html.escape(title)}</h1>"] + [f"<p>{_inline_md(t)}</p>" for t in intro]
    for s in sections:
        parts.append(f"<section><h2>{html.escape(s.title)}</h2>")
        parts += [f"<p>{_inline_md(t)}</p>" for t in s.text]
        if s.table:
            parts.append(_table_html(s.table))
        parts += [f'<figure><img src="{html.escape(str(p.relative_to(out)))}" loading="lazy" alt="{html.escape(cap)}">'
                  f"<figcaption>{html.escape(cap)}</figcaption></figure>" for cap, p in s.figures]
        parts.append("</section>")
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title><style>
body{{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}}
table{{border-collapse:collapse;margin:1em 0;font-size:14px}}td,th{{border:1px solid #ccc;padding:4px 8px}}
th{{background:#f2f2f2}}figure{{display:inline-block;margin:8px;vertical-align:top}}img{{max-width:100%}}
figcaption{{font-size:13px;color:#555}}code{{background:#f4f4f4;padding:0 3px}}</style></head><body>
{''.join(parts)}</body></html>"""


def write_page(out: Path, title: str, intro: list[str], sections: list[Section]) -> None:
    """``report.md`` and ``report.html`` under ``out``; figures are referenced by relative path, never inlined."""
    (out / "report.md").write_text(_md(title, intro, sections, out))
    (out / "report.html").write_text(_html(title, intro, sections, out))


def training_seeds_sections(study: dict[str, Any]) -> list[Section]:
    """The learned rows over training seeds (each seed its own SFT run and GRPO runs from it), and the paired
    tests made within each training seed."""
    seeds = study.get("train_seeds", [0])
    summary = study.get("training_seeds") or {"conditions": {}, "pairs": {}}
    title = "Training seeds"
    if len(seeds) < 2:
        return [Section(title, [f"This preset trains one seed ({seeds[0]}): every learned row above is one SFT run "
                               "and GRPO runs from it, and their spread over training seeds is not measured here "
                               "(it can exceed the evaluation spread: `--preset study` trains 3 seeds)."])]
    head = ["condition"] + [f"seed {t}" for t in seeds] + ["mean ± std over training seeds"]
    body = [[name] + [f"{c['per_seed'][str(t)]:.3f}" if str(t) in c["per_seed"] else "-" for t in seeds]
            + [_fmt(c["mean"], c["std"] or 0.0)] for name, c in summary["conditions"].items()]
    pairs = [[comp, t, r["n"], r["only_a"], r["only_b"], f"{r['difference']:+.3f}", _p(r["p_mcnemar"])]
             for comp, per in summary["pairs"].items() for t, r in per.items()]
    return [Section(title, ["Each training seed is its own SFT run (initialization and batch order) and GRPO "
                            "runs from it (their groups and samples); success over all test episodes."],
                    md_table(head, body)),
            Section("Paired within each training seed", ["Each GRPO run against its own warm start (and each "
                                                         "ablation against the standard run of its seed), on the "
                                                         "same test seeds."],
                    md_table(["comparison (A vs B)", "training seed", "seeds", "A only", "B only", "A - B",
                              "exact McNemar p"], pairs))]


def write_report(out: Path, study: dict[str, Any], runs: dict[str, Path], preset: StudyPreset) -> None:
    """The memory-planner study's page: main result, buffer ablation, paired tests, stage funnel, RL training,
    episodes, every task's baselines and the stage timings."""
    rows = study["conditions"]
    sets = study["eval_seed_sets"]
    n_per = sets[0][1] - sets[0][0] + 1
    intro = [f"Command: `{study['command']}` (preset `{preset.name}`; wall time {wall_text(study)}).",
             f"Task {study['task']}, held-out test seeds in {len(sets)} disjoint sets of {n_per} "
             f"({sets[0][0]}-{sets[-1][1]}); greedy decoding; the oracle drives press and put-down, the planner "
             f"every pick. Success is over valid episodes (well-formed outputs), as the paper reports; mean ± std "
             f"across the seed sets, with a Wilson interval on the pooled episodes. SFT: {preset.sft_episodes} "
             f"oracle episodes per Permanence task, a {preset.sft_steps}-step schedule"
             + (f" trained to its step {preset.rl_init_step}" if preset.rl_init_step else "")
             + f"; RL from SFT step {preset.rl_init_step or preset.sft_steps} (the `sft` row), "
             f"{preset.rl_steps} steps of {preset.groups} groups x {preset.group_size} episodes, lr "
             f"{preset.rl_lr:g}, temperature {preset.rl_temperature:g}, frozen: {preset.rl_freeze}, credit: {preset.rl_credit}; training seeds "
             f"{', '.join(map(str, study.get('train_seeds', [0])))}."]
    success = plot_success(rows, out / "success.png", f"{study['task']}: held-out test seeds")
    sections = [Section(f"Main result ({MEMORY_PAPER}, tables 4 and 6)", table=conditions_table_md(rows),
                        figures=[("success per condition: bars are means over seed sets, dots the sets", success)]),
                Section(f"Buffer ablation, RL-trained the same way ({MEMORY_PAPER}, table 8)",
                        table=ablation_table_md(rows))]
    pairs = paired_md(rows)
    if pairs:
        sections.append(Section("Paired on the same seeds", [
            "Each comparison runs both planners on the same held-out seeds; the counts are the episodes that "
            "succeed under one only (success over all episodes). The exact McNemar test asks whether those two "
            "counts differ by more than chance."], pairs))
    sections += training_seeds_sections(study)
    sections.append(Section("Where episodes end (stages passed / reached, pooled)", table=funnel_md(rows)))
    training = plot_training(runs, out / "training.png")
    sections.append(Section("RL training", table=rl_table_md(runs),
                            figures=[("reward per step (every rollout faded) and cumulative optimizer steps",
                                      training)] if training else []))
    seeds = [sets[0][0] + k for k in range(preset.videos)]
    vids = [v for r in rows if r["name"] in ("oracle", "sft", "grpo")
            for v in episode_video(out, r["name"], study["task"], seeds, r["planner"], r["memory"])]
    if vids:
        sections.append(Section("Episodes", ["The camera frame with the current subgoal, the recent window "
                                             "(gold: the oracle's keyframes) and the keyframe buffer."],
                                figures=vids))
    if study.get("suite"):
        n = study["suite"][0]["oracle"]["episodes"]
        task_vids = [v for r in study["suite"]
                     for v in episode_video(out, f"task-{r['task']}", r["task"], [sets[0][0]], "oracle")]
        sections.append(Section(f"Every task: oracle and memoryless ({MEMORY_PAPER}, table 3)", [
            f"{n} held-out test episodes per task and planner; the memoryless planner sees only the current "
            f"frame, so the gap is what a memory has to close. One oracle episode per task below."],
            suite_table_md(study["suite"]), task_vids))
    sections.append(timings_section(study))
    prov = provenance_section(out)
    if prov is not None:
        sections.append(prov)
    write_page(out, "robosteer demo: streaming GRPO for a memory-augmented planner", intro, sections)


__all__ = ["Section", "ablation_table_md", "md_table", "conditions_table_md", "funnel_md", "paired_md", "plot_success",
           "plot_training", "provenance_section", "rl_table_md", "suite_table_md", "training_seed_summary", "wall_text", "write_page",
           "write_report"]
