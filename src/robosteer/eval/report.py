"""Markdown tables in the seeds' layout."""

from __future__ import annotations


def baseline_table_md(rows: list[dict], title: str = "") -> str:
    """One row per (task, planner) eval result dict."""
    out = [f"### {title}", ""] if title else []
    out += [
        "| task | planner | episodes (valid) | success | 95% CI (Wilson) | mean progress | failures |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["success_ci95"]
        fails = ", ".join(f"{k} {v}" for k, v in sorted(r["failure_reasons"].items(), key=lambda kv: -kv[1]))
        out.append(
            f"| {r['task']} | {r['planner']} | {r['episodes']} ({r['valid_episodes']}) | {r['success_rate']:.3f} | "
            f"[{lo:.3f}, {hi:.3f}] | {r['mean_progress']:.3f} | {fails or '-'} |"
        )
    return "\n".join(out) + "\n"
