"""`robosteer demo --study guidance` end to end at a tiny scale: the video planner trained, lambda and rho
chosen on training states only, every table row evaluated on the same episodes as plain DDIM and paired with
it, the report written, and a rerun that finds every stage done."""

import json

import pytest
from checks import mcnemar_by_hand

pytest.importorskip("diffusers")


def _preset():
    from robosteer.study.guidance import GuidancePreset

    return GuidancePreset("test", "quick", {"tasks": "", "episodes_per_task": 1, "steps": 4,
                                            "val_episodes": 1, "size": 16, "channels": "8,16", "embed_dim": 16,
                                            "frames": 3, "batch": 4},
                          tasks=("press_button", "blue_on_pad"), eval_states=3, trials=2, select_states=2,
                          select_lambdas=(0.5,), select_rhos=(0.0, 1.0), curve_lambdas=(0.3, 0.7), steps=2,
                          showcase=1, chains=2)


def test_guidance_study_pairs_every_row_and_resumes(tmp_path):
    from robosteer.study.guidance import run_guidance_study

    out = tmp_path / "study"
    study = run_guidance_study(_preset(), out, log=lambda m: None)
    n = 2 * 3 * 2  # tasks x states x trials
    bases = {"table1": study["table1"][0], "table2": study["table2"][0], "table3": study["table3"][-1]}
    for table in ("table1", "table2", "table3"):
        for r in study[table]:
            assert r["episodes"] == n and len(r["per_set"]) == 2
            if "paired" in r:  # the discordant counts agree with the two rows' own success counts
                pr, base = r["paired"], bases[table]
                assert pr["n"] == n and r["successes"] - base["successes"] == pr["only_row"] - pr["only_base"]
                assert pr["p_mcnemar"] == pytest.approx(mcnemar_by_hand(pr["only_base"], pr["only_row"]), rel=1e-9)
    assert [r["name"] for r in study["table1"]][0] == "nr-ddim"
    assert all(r["replan"] == "full" for r in study["table2"])
    assert [r["name"] for r in study["table3"]] == ["lambda 0.3", "lambda 0.7", "lambda 1 (plain DDIM)"]
    assert [r["name"] for r in study["chains"]] == ["chains-ddim", "chains-bidir-goal", "chains-vibid-goal"]
    for r in study["chains"]:  # the mean tasks done in a row is the sum of the shares doing at least k
        assert r["chains"] == 2 and [a["k"] for a in r["at_least"]] == list(range(1, len(r["at_least"]) + 1))
        assert r["avg_seq_len"] == pytest.approx(sum(a["share"] for a in r["at_least"]), abs=1e-12)
    assert all(s >= 1000 for s in study["selection"]["states"])  # chosen on training states only
    ch = study["selection"]["chosen"]
    opt = next(r for r in study["table2"] if r["name"] == "full-bidir-goal-opt")
    assert (opt["sampler"]["lam"], opt["sampler"]["rho"]) == (ch["lam"], ch["rho"])
    for f in ("report.md", "report.html", "study.json", "lambda.png", "table1.png", "selection/heatmap.png",
              "showcase/nr-ddim/episode0.png", "video/samples.png"):
        assert (out / f).is_file(), f
    md = (out / "report.md").read_text()
    assert "McNemar" in md and "harmful at every lambda" in md
    again = run_guidance_study(_preset(), out, log=lambda m: None)
    assert [r["success_mean"] for r in again["table1"]] == [r["success_mean"] for r in study["table1"]]
    assert not any(k.startswith(("train ", "evaluate ", "choose")) for k in again["stage_seconds"])
    saved = json.loads((out / "evals" / "nr-ddim.json").read_text())
    assert saved["tasks"][0]["per_episode"][0]["seed"] == "0/0"
