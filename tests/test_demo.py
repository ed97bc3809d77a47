"""The main job end to end on a micro preset (the quick preset runs the same stages, only bigger)."""

import json

import pytest
import torch
from checks import wilson_by_hand

from robosteer.errors import RobosteerError
from robosteer.study import StudyPreset, eval_seed_sets, run_study

MICRO = StudyPreset("micro", sft_episodes=6, sft_preset="quick", sft_steps=12, rl_steps=1, group_size=2, groups=1,
                   eval_sets=2, eval_episodes=2, videos=1, suite_episodes=2,
                   rl_init_step=12, rl_temperature=0.7, rl_freeze="memory")  # as the study preset, in miniature


def test_eval_seed_sets_are_disjoint_test_seeds():
    sets = eval_seed_sets(5, 40)
    flat = [s for block in sets for s in block]
    assert len(flat) == len(set(flat)) == 200 and flat[0] == 20260601


def test_demo_runs_every_stage_and_resumes(tmp_path):
    out = tmp_path / "demo"
    logs = []
    study = run_study(MICRO, out, log=logs.append)
    names = [c["name"] for c in study["conditions"]]
    assert names == ["oracle", "memoryless", "none", "sft", "grpo", "grpo-reset", "grpo-no-fifo"]
    for c in study["conditions"]:
        assert c["episodes"] == 4 and len(c["per_set"]) == 2 and len(c["outcomes"]) == 4
        k = sum(c["outcomes"].values())  # the per-seed outcomes behind the summary figures
        assert c["pooled_success_all"] == k / 4
        assert c["pooled_ci95_all"] == pytest.approx(wilson_by_hand(k, 4), abs=1e-12)
        assert c["success_mean"] == pytest.approx(sum(c["per_set"]) / 2, abs=1e-12)
    assert {c["name"]: c["memory"] for c in study["conditions"]}["grpo-reset"] == "reset"
    for f in ("report.md", "report.html", "study.json", "training.png", "success.png"):
        assert (out / f).stat().st_size > 0, f
    md = (out / "report.md").read_text()
    assert "Buffer ablation" in md and "grpo-no-fifo" in md and "robosteer demo --preset micro" in md
    assert "Every task" in md and md.count("task-") >= 16  # the per-task section: table and one video each
    assert len(study["suite"]) == 16 and all(r["oracle"]["episodes"] == 2 for r in study["suite"])
    by = {c["name"]: c for c in study["conditions"]}  # per-seed outcomes feed the paired tests
    assert all(len(c["outcomes"]) == 4 for c in study["conditions"])
    assert sum(by["grpo"]["outcomes"].values()) == round(by["grpo"]["pooled_success_all"] * 4)
    assert "Paired on the same seeds" in md and "grpo vs sft" in md
    prov = md[md.index("## How the runs were made"):]  # each trained run's record, from its run.json
    assert "| grpo |" in prov and torch.__version__ in prov and "1 x " in prov
    assert "This preset trains one seed (0)" in md and study["train_seeds"] == [0]
    page = (out / "report.html").read_text()  # a light page: figures are files beside it, each one there
    import re

    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert "data:" not in page and len(page) < 200_000 and len(srcs) >= 16 + 3
    assert all((out / s).stat().st_size > 0 for s in srcs)
    assert page.index("success.png") < page.index("Buffer ablation")  # each plot beside the table it shows
    metrics = [json.loads(x) for x in (out / "grpo" / "metrics.jsonl").read_text().splitlines()]
    assert metrics[-1]["step"] == 1 and "rewards" in metrics[-1]
    # a rerun finds every stage done and recomputes nothing but the report
    logs.clear()
    again = run_study(MICRO, out, log=logs.append, workers=2)  # the parallel path finds them done too
    assert [c["pooled_success"] for c in again["conditions"]] == [c["pooled_success"] for c in study["conditions"]]
    assert again["stage_seconds"]["sft"] < 5 and again["stage_seconds"]["train grpo"] < 5
    # ... and the report still tells what the stages cost, summed over both runs
    assert again["invocations"] == 2 and again["wall_s_total"] >= study["wall_s"] + again["wall_s"] - 1e-6
    for k in ("sft", "train grpo", "baseline oracle"):
        assert again["stage_seconds_total"][k] >= study["stage_seconds"][k]
    md = (out / "report.md").read_text()
    assert "over 2 runs" in md and "seconds, all runs" in md
    (out / "timings.json").write_text("{not json")  # a damaged ledger costs its history, not the study
    old = out / "evals" / "sft-set0.json"  # a summary from before outcomes were kept is evaluated again
    d = json.loads(old.read_text())
    kept = d.pop("outcomes")
    old.write_text(json.dumps(d))
    logs.clear()
    third = run_study(MICRO, out, log=logs.append)
    assert any("timings.json is unreadable" in m for m in logs) and third["invocations"] == 1
    assert [c["pooled_success"] for c in third["conditions"]] == [c["pooled_success"] for c in study["conditions"]]
    assert json.loads(old.read_text())["outcomes"] == kept


def test_training_seeds_give_each_seed_its_sft_run_grpo_runs_and_paired_tests(tmp_path):
    """With two training seeds every learned row exists per seed (its own SFT initialization and batch order,
    GRPO runs from that warm start with their own groups), the report holds each seed's value and the mean and
    std, and each GRPO run is paired with its own warm start."""
    import dataclasses

    import numpy as np
    from safetensors.numpy import load_file

    two = dataclasses.replace(MICRO, train_seeds=(0, 1), ablations=("reset",))
    study = run_study(two, tmp_path / "demo", log=lambda m: None)
    names = [c["name"] for c in study["conditions"]]
    assert names == ["oracle", "memoryless", "none", "sft", "grpo", "grpo-reset", "sft-s1", "grpo-s1",
                     "grpo-reset-s1"]
    out = tmp_path / "demo"
    w0, w1 = (load_file(str(out / d / "last" / "model.safetensors")) for d in ("sft", "sft-s1"))
    assert any(not np.array_equal(w0[k], w1[k]) for k in w0)
    cfg = json.loads((out / "grpo-s1" / "config.json").read_text())
    assert cfg["seed"] == 1 and cfg["init"].endswith("sft-s1/checkpoints/000012")
    ts = study["training_seeds"]
    assert set(ts["conditions"]["grpo"]["per_seed"]) == {"0", "1"} and ts["conditions"]["grpo"]["std"] is not None
    assert set(ts["pairs"]["grpo vs sft"]) == {"0", "1"} and "grpo-reset vs grpo" in ts["pairs"]
    md = (out / "report.md").read_text()
    assert "Paired within each training seed" in md and "seed 1" in md
    one = MICRO  # one seed: the report says the spread over training seeds is not measured
    assert one.train_seeds == (0,)
    with pytest.raises(RobosteerError, match="train_seeds must be distinct"):
        run_study(dataclasses.replace(MICRO, train_seeds=(1, 1)), tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_rl_from_an_sft_checkpoint_that_is_never_saved_is_refused_before_any_work(tmp_path):
    import dataclasses

    import pytest

    from robosteer.study import STUDY_PRESETS as PRESETS
    from robosteer.errors import RobosteerError

    bad = dataclasses.replace(MICRO, rl_init_step=7)  # the quick SFT preset saves every 60 steps and at 12
    with pytest.raises(RobosteerError, match="rl_init_step 7"):
        run_study(bad, tmp_path / "demo")
    assert not (tmp_path / "demo").exists()
    with pytest.raises(RobosteerError, match="--workers must be >= 1"):
        run_study(MICRO, tmp_path / "demo", workers=0)
    assert not (tmp_path / "demo").exists()
    study = PRESETS["study"]  # the preset in which GRPO beats its warm start (docs/results/grpo.md)
    assert study.rl_init_step == 1000 and study.groups == 16 and study.rl_freeze == "memory"


def test_conditions_in_worker_processes_equal_the_one_process_run(tmp_path):
    """The GRPO conditions trained and evaluated in two worker processes (one torch thread each) give the
    same rows and the same training rewards as the whole study in this process on one thread."""
    import torch

    saved = torch.get_num_threads()
    try:
        one = run_study(MICRO, tmp_path / "one", log=lambda m: None, threads=1)
        two = run_study(MICRO, tmp_path / "two", log=lambda m: None, threads=1, workers=2)
    finally:
        torch.set_num_threads(saved)
    assert "conditions in parallel (wall)" in two["stage_seconds"]
    keys = ("name", "memory", "per_set", "pooled_success", "valid_episodes", "mean_progress", "stage_funnel")
    assert [{k: c[k] for k in keys} for c in two["conditions"]] == [{k: c[k] for k in keys} for c in one["conditions"]]
    for name in ("grpo", "grpo-reset", "grpo-no-fifo"):
        r1, r2 = ([json.loads(x)["rewards"] for x in (tmp_path / d / name / "metrics.jsonl").read_text().splitlines()]
                  for d in ("one", "two"))
        assert r1 == r2, name


def test_determinism_check_gives_the_same_fingerprint_twice(tmp_path):
    """``benchmarks/check_determinism.py`` (used to tell a code change from a CPU's float arithmetic) gives the
    same dataset digest and SFT loss in two fresh processes on one thread."""
    import json
    import math
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    got = []
    for name in ("a", "b"):
        cmd = [sys.executable, str(root / "benchmarks" / "check_determinism.py"), "--out", str(tmp_path / name),
               "--episodes", "8", "--sft-steps", "2"]
        subprocess.run(cmd, check=True, capture_output=True, cwd=root, timeout=300)
        got.append(json.loads((tmp_path / name / "determinism.json").read_text()))
    assert got[0] == got[1]
    assert len(got[0]["data_sha256_16"]) == 16 and got[0]["sft"]["step"] == 2
    assert math.isfinite(got[0]["sft"]["train/loss"]) and got[0]["sft"]["train/loss"] > 0
    assert "grpo" not in got[0]  # no warm start given: SFT only


def test_determinism_check_refuses_bad_input_in_one_line_and_keeps_files(tmp_path):
    """A missing warm start fails before any work; a folder of other files is refused and left as it was."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "check_determinism.py"

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, timeout=120)

    r = run("--out", str(tmp_path / "new"), "--init", f"ckpt:{tmp_path / 'nope'}")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert r.stderr.startswith("error: checkpoint not found:") and not (tmp_path / "new").exists()
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "results.json").write_text("{}")
    r = run("--out", str(keep))
    assert r.returncode == 2 and "holds other files" in r.stderr and r.stderr.strip().count("\n") == 0
    assert [p.name for p in keep.iterdir()] == ["results.json"]


def test_the_gpu_presets_shape_on_the_cpu(tmp_path):
    """The gpu preset's layout through the same code on the CPU: one shared SFT warm start, GRPO for every
    training seed paired with it, the ablations for the first seed only, envs in worker processes, the DAPO
    budget drawn at once."""
    import dataclasses

    p = dataclasses.replace(MICRO, name="micro-gpu", train_seeds=(0, 1), shared_sft=True, ablation_seeds=(0,),
                            procs=2, rl_draw_all=True, rl_max_groups_drawn=2)
    study = run_study(p, tmp_path / "g", log=lambda m: None, threads=1)
    names = [c["name"] for c in study["conditions"]]
    assert names == ["oracle", "memoryless", "none", "sft", "grpo", "grpo-reset", "grpo-no-fifo", "grpo-s1"]
    assert not (tmp_path / "g" / "sft-s1").exists()
    pairs = study["training_seeds"]["pairs"]["grpo vs sft"]
    assert set(pairs) == {"0", "1"}  # both seeds' GRPO against the one warm start
    cfg = json.loads((tmp_path / "g" / "grpo-s1" / "config.json").read_text())
    assert cfg["init"].endswith("sft/checkpoints/000012") and cfg["procs"] == 2 and cfg["draw_all"] is True
    ms = [json.loads(x) for x in (tmp_path / "g" / "grpo-s1" / "metrics.jsonl").read_text().splitlines()]
    assert [m["groups_drawn"] for m in ms if "groups_drawn" in m] == [2]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_gpu_preset_without_cuda_is_one_line_and_writes_nothing(tmp_path):
    import subprocess
    import sys

    from robosteer.study.presets import auto_preset

    assert auto_preset()[0] == "default"
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "robosteer", "demo", "--preset", "gpu", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "CUDA" in lines[0] and "--preset default" in lines[0], r.stderr
    assert not out.exists()
    r = subprocess.run([sys.executable, "-m", "robosteer", "train", "--preset", "gpu", "--init", "ckpt:x", "--out",
                        str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "CUDA" in r.stderr
    assert not out.exists()


def test_conditions_side_by_side_share_the_env_processes():
    import dataclasses

    from robosteer.study import STUDY_PRESETS
    from robosteer.study.presets import env_procs

    twelve = dataclasses.replace(MICRO, procs=12)
    assert [env_procs(twelve, k) for k in (1, 2, 5, 20)] == [12, 6, 2, 1]
    assert env_procs(MICRO, 5) == 0  # envs in the job's own process stay there
    gpu = STUDY_PRESETS["gpu"]  # its five GRPO conditions (3 training seeds, 2 ablations) train at once
    assert gpu.workers == len(gpu.train_seeds) + len(gpu.ablations) * len(gpu.ablation_seeds) == 5
