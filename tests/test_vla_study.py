"""`robosteer demo --study prompt` end to end at a tiny scale: every row trained, evaluated on the same episodes
as vanilla and paired with it; the report and its plots written; a rerun resumes from the finished stages."""

import json

import pytest
from checks import mcnemar_by_hand

from robosteer.errors import RobosteerError


def _preset():
    from robosteer.study.prompt import PromptPreset

    return PromptPreset("test", dict(tasks="press_button", demos_per_task=16, steps=300, batch=32, hidden=32, layers=1,
                                     heads=2, keypoints=8),
                        task="press_button", steps=2, eval_states=6, eval_sets=2, bc_eval_trials=0, diag_states=4,
                        diag_trials=2, warm_steps=3, train={"k": 4, "max_draws": 2})


def test_prompt_study_runs_every_row_paired_with_vanilla_and_resumes(tmp_path):
    from robosteer.study.prompt import ROWS, run_prompt_study

    out = tmp_path / "study"
    study = run_prompt_study(_preset(), out, log=lambda m: None)
    names = [r["name"] for r in study["rows"]]
    assert names[0] == "vanilla"
    assert set(names[1:]) | set(study["skipped"]) == {n for n, _ in ROWS}
    assert not set(study["skipped"]) - {"prefix-curriculum"}  # only the curriculum may lack states
    for r in study["rows"][1:]:
        assert r["paired"]["n"] == 6 * 2 == r["episodes"]  # the same (state, trial) episodes as vanilla
        pr, base = r["paired"], study["rows"][0]
        assert r["successes"] - base["successes"] == pr["only_row"] - pr["only_vanilla"]
        assert pr["p_mcnemar"] == pytest.approx(mcnemar_by_hand(pr["only_vanilla"], pr["only_row"]), rel=1e-9)
        assert r["train"]["steps"] == 2
        assert len(r["per_set"]) == 2
    by = {r["name"]: r for r in study["rows"]}
    assert by["soft_prompt-batch"]["train"]["parameters"] == 4 * 32  # K x d
    assert by["prefix-batch"]["train"]["parameters"] == 1 * 2 * 2 * 4 * 16 + 1  # K, V and the gate
    assert by["soft_prompt-bc_warm_start"]["config"]["bc_steps"] == 3
    assert all(r["config"]["group_by"] == "state" for n, r in by.items() if n.endswith("-state"))
    for f in ("report.md", "report.html", "study.json", "rows.png", "states_vanilla.png", "curriculum/states.json"):
        assert (out / f).is_file(), f
    md = (out / "report.md").read_text()
    assert "McNemar" in md and "intraclass correlation" in md
    diag = json.loads((out / "curriculum" / "states.json").read_text())
    assert all(s["state"] >= 1000 for s in diag["states"])  # the curriculum reads training states only
    # a rerun finds every stage done and reproduces the numbers
    again = run_prompt_study(_preset(), out, log=lambda m: None)
    assert [r["success_mean"] for r in again["rows"]] == [r["success_mean"] for r in study["rows"]]
    assert not any(k.startswith(("train ", "evaluate ", "behaviour")) for k in again["stage_seconds"])


def test_unknown_prompt_preset_and_study_are_one_line_errors():
    import subprocess
    import sys

    from robosteer.study.prompt import get_prompt_preset

    with pytest.raises(RobosteerError, match="did you mean 'quick'"):
        get_prompt_preset("quik")
    r = subprocess.run([sys.executable, "-m", "robosteer", "demo", "--study", "prompts"], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "unknown --study 'prompts'" in r.stderr
