import json
import subprocess
import sys

import pytest
from checks import mcnemar_by_hand, wilson_by_hand
from PIL import Image


def run(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "robosteer", *args], capture_output=True, text=True, timeout=300)
    if check:
        assert p.returncode == 0, p.stderr
    return p


def test_tasks_lists_suite_and_difficulties():
    out = run("tasks").stdout
    for name in ("ButtonUnmask", "VideoUnmask", "ButtonUnmaskSwap", "VideoUnmaskSwap"):
        assert name in out
    assert "permanence" in out and "easy, medium, hard" in out


def test_eval_writes_the_promised_json(tmp_path):
    path = tmp_path / "sub" / "r.json"
    out = run("eval", "--task", "ButtonUnmaskSwap", "--planner", "oracle", "--episodes", "20", "--json", str(path))
    assert "ButtonUnmaskSwap" in out.stdout
    r = json.loads(path.read_text())
    for key in ("task", "planner", "split", "seeds", "episodes", "valid_episodes", "success_rate", "success_ci95",
                "mean_progress", "env_steps", "wall_s"):
        assert key in r
    assert r["episodes"] == 20 and r["split"] == "test" and r["seeds"] == "20260601-20260620"
    eps = r["per_episode"]
    assert len(eps) == 20 and [e["seed"] for e in eps] == list(range(20260601, 20260621))
    k, n = sum(e["success"] for e in eps if e["valid"]), sum(e["valid"] for e in eps)
    assert n == r["valid_episodes"] and 0 < k < n  # the oracle wins most episodes, slips lose some
    assert r["success_rate"] == k / n
    assert r["success_ci95"] == pytest.approx(wilson_by_hand(k, n), abs=1e-12)
    assert r["env_steps"] > 20 * 50 and r["planner_stages"] == ["pick"]
    prov = r["provenance"]  # how the figure was made
    assert prov["command"] == f"robosteer eval --task ButtonUnmaskSwap --planner oracle --episodes 20 --json {path}"
    assert prov["device"] == "cpu" and prov["world_size"] == 1 and "torch" in prov["libraries"]


def test_seeds_override_split_and_memoryless_runs(tmp_path):
    path = tmp_path / "m.json"
    run("eval", "--task", "VideoUnmask", "--planner", "memoryless", "--seeds", "100-109", "--difficulty", "hard",
        "--memory", "none", "--json", str(path))
    r = json.loads(path.read_text())
    assert r["split"] == "custom" and r["seeds"] == "100-109" and r["seed_splits"] == {"train": 10}
    assert r["difficulty"] == "hard" and r["memory"] == "none" and r["episodes"] == 10


@pytest.mark.parametrize(
    "args,needle",
    [
        (["eval", "--task", "ButonUnmask"], "did you mean 'ButtonUnmask'"),
        (["eval", "--task", "ButtonUnmask", "--planner", "orcle"], "did you mean 'oracle'"),
        (["eval", "--task", "ButtonUnmask", "--difficulty", "medum"], "did you mean 'medium'"),
        (["eval", "--task", "ButtonUnmask", "--seeds", "9-3"], "below start"),
        (["eval", "--task", "ButtonUnmask", "--split", "tset"], "did you mean 'test'"),
        (["eval", "--task", "ButtonUnmask", "--oracle-stages", "prss"], "did you mean 'press'"),
        (["eval", "--task", "ButtonUnmask", "--json", "/"], "is a directory"),
        (["render", "--task", "ButtonUnmask", "--seed", "1", "--out", "x.mp4"], "must end in .gif"),
        (["sft", "train", "--out", "/tmp/rs-x", "--tiny", "d_modle=64"], "did you mean 'd_model'"),
        (["sft", "train", "--out", "/tmp/rs-x", "--tiny", "d_model=big"], "expected a int"),
        (["sft", "train", "--out", "/tmp/rs-x", "--data", "/nonexistent"], "missing manifest"),
        (["sft", "build", "--out", "/tmp/rs-y", "--tasks", "suite:permanense"], "did you mean 'permanence'"),
        (["sft", "build", "--out", "/tmp/rs-y2", "--swap-free", "2"], "--swap-free must be in [0, 1]"),
        (["train", "--out", "/tmp/rs-z", "--algo", "grop", "--init", "ckpt:/x"], "did you mean 'grpo'"),
        (["train", "--out", "/tmp/rs-z", "--init", "ckpt:/nonexistent"], "checkpoint not found"),
        (["train", "--out", "/tmp/rs-z"], "--init is required"),
        (["train", "--out", "/tmp/rs-z", "--init", "ckpt:/x", "--memory", "nofifo"], "did you mean 'no_fifo'"),
        (["train", "--out", "/tmp/rs-z", "--init", "ckpt:/x", "--reward", "dense"], "unknown reward"),
        (["demo", "--preset", "quik", "--out", "/tmp/rs-d"], "did you mean 'quick'"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, needle):
    p = run(*args, check=False)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], p.stderr


def test_render_writes_an_annotated_gif(tmp_path):
    path = tmp_path / "ep.gif"
    out = run("render", "--task", "VideoUnmaskSwap", "--seed", "20260601", "--planner", "oracle", "--out", str(path))
    assert "->" in out.stdout
    im = Image.open(path)
    assert im.n_frames > 40 and im.size[0] > 256  # frame plus the window / buffer panel


def test_sft_build_train_eval_probe_end_to_end(tmp_path):
    data, rundir = tmp_path / "data", tmp_path / "run"
    out = run("sft", "build", "--out", str(data), "--tasks", "ButtonUnmask,VideoUnmask", "--episodes", "8",
                        "--val-episodes", "2")
    assert "train rows" in out.stdout
    run("sft", "train", "--data", str(data), "--out", str(rundir), "--preset", "quick", "--steps", "20",
        "--save-every", "10", "--eval-every", "10")
    assert (rundir / "last" / "config.json").exists() and (rundir / "metrics.jsonl").exists()
    assert sorted(p.name for p in (rundir / "checkpoints").iterdir()) == ["000010", "000020"]
    again = run("sft", "train", "--data", str(data), "--out", str(rundir), check=False)
    assert again.returncode == 2 and "--resume" in again.stderr
    run("sft", "train", "--out", str(rundir), "--resume", "--steps", "30")
    assert (rundir / "checkpoints" / "000030").exists()
    path = tmp_path / "e.json"
    run("eval", "--task", "ButtonUnmask", "--planner", f"ckpt:{rundir}/last", "--episodes", "6", "--json", str(path))
    r = json.loads(path.read_text())
    assert r["episodes"] == 6 and r["valid_episodes"] + sum(r["invalid_outputs"].values()) >= 6
    assert set(r["invalid_outputs"]) <= {"not_json", "missing_field", "bad_type", "bad_coordinate", "bad_position"}
    pj = tmp_path / "p.json"
    run("probe", "--planner", f"ckpt:{rundir}/last", "--task", "ButtonUnmask", "--episodes", "4", "--shift", "40",
        "--json", str(pj))
    p = json.loads(pj.read_text())
    assert [row["policy"] for row in p["table"]] == ["oracle", "planner", "shifted 40px"]



def test_missing_checkpoint_is_one_line(tmp_path):
    p = run("eval", "--task", "ButtonUnmask", "--planner", f"ckpt:{tmp_path}/nope", check=False)
    assert p.returncode == 2 and "checkpoint not found" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_compare_pairs_two_evaluations_seed_by_seed(tmp_path):
    a, b, out = tmp_path / "oracle.json", tmp_path / "memoryless.json", tmp_path / "cmp.json"
    run("eval", "--task", "ButtonUnmaskSwap", "--planner", "oracle", "--seeds", "500-529", "--json", str(a))
    run("eval", "--task", "ButtonUnmaskSwap", "--planner", "memoryless", "--seeds", "510-539", "--json", str(b))
    p = run("compare", str(a), str(b), "--json", str(out))
    assert "exact McNemar p" in p.stdout and "not paired: 10 episodes of A, 10 of B" in p.stdout
    r = json.loads(out.read_text())
    ea = {e["seed"]: e["success"] for e in json.loads(a.read_text())["per_episode"]}
    eb = {e["seed"]: e["success"] for e in json.loads(b.read_text())["per_episode"]}
    common = range(510, 530)  # only the 20 seeds both ran are paired
    assert r["n"] == 20 and r["only_a"] == sum(ea[s] and not eb[s] for s in common)
    assert r["only_b"] == sum(eb[s] and not ea[s] for s in common)
    assert r["a"]["successes"] == sum(ea[s] for s in common) and r["only_a"] > r["only_b"]  # the oracle remembers
    assert r["p_mcnemar"] == pytest.approx(mcnemar_by_hand(r["only_a"], r["only_b"]), rel=1e-9)


@pytest.mark.parametrize("content,needle", [(None, "no such evaluation file"), ("{oops", "not JSON"),
                                            ('{"x": 1}', "not an evaluation summary")])
def test_compare_refuses_bad_files_in_one_line(tmp_path, content, needle):
    bad = tmp_path / "bad.json"
    if content is not None:
        bad.write_text(content)
    p = run("compare", str(bad), str(bad), check=False)
    assert p.returncode != 0 and needle in p.stderr and "Traceback" not in p.stderr


def test_compare_pairs_one_task_of_a_multi_task_evaluation(tmp_path):
    from robosteer.eval.compare import compare_files
    from robosteer.errors import RobosteerError

    def summary(name, outcomes):
        return {"planner": name, "tasks": [{"task": t, "per_episode": [{"seed": f"{s}/corner", "success": v}
                                                                        for s, v in enumerate(vs)]}
                                           for t, vs in outcomes.items()]}

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(summary("A", {"press": [1, 1, 1, 0], "open": [0, 0, 0, 0]})))
    b.write_text(json.dumps(summary("B", {"press": [0, 0, 1, 0], "open": [1, 1, 0, 0]})))
    press = compare_files(a, b, task="press")
    assert press["n"] == 4 and press["only_a"] == 2 and press["only_b"] == 0 and press["a"]["tasks"] == ["press"]
    both = compare_files(a, b)
    assert both["n"] == 8 and both["only_b"] == 2
    with pytest.raises(RobosteerError, match="not in both evaluations"):
        compare_files(a, b, task="stack")
    p = run("compare", str(a), str(b), "--task", "open")
    assert "A - B = -0.500" in p.stdout


def test_compare_refuses_evaluations_on_different_seeds(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    run("eval", "--task", "ButtonUnmask", "--planner", "oracle", "--seeds", "100-104", "--json", str(a))
    run("eval", "--task", "ButtonUnmask", "--planner", "oracle", "--seeds", "200-204", "--json", str(b))
    p = run("compare", str(a), str(b), check=False)
    assert p.returncode != 0 and "share no (task, seed) episodes" in p.stderr and "Traceback" not in p.stderr


def test_bench_env_runs_from_the_installed_package_outside_a_checkout(tmp_path):
    """``robosteer bench env`` needs no source checkout: the program ships in ``robosteer.bench``; the JSON
    holds MemTable's vectorized and single-episode rates and every task's."""
    import json
    import subprocess
    import sys

    out = tmp_path / "env.json"
    r = subprocess.run([sys.executable, "-m", "robosteer", "bench", "env", "--seconds", "0.2", "--episodes", "8",
                        "--no-simulators", "--json", str(out)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(out.read_text())
    assert got["vectorized"]["env_steps_per_s"] > 0 and got["single"]["episodes"] > 0
    assert got["suite"]["tasks"] == 16 and got["simulators"] == {} and "skipped" in got["maniskill"]


@pytest.mark.parametrize("args,needle", [
    (("eval", "--task", "ButtonUnmask", "--epsiodes", "3"), "No such option: --epsiodes (Possible options: --episodes)"),
    (("eval", "--task", "ButtonUnmask", "--ray-workers", "-1"), "Invalid value for '--ray-workers'"),
    (("eval", "--task", "ButtonUnmask", "--episodes", "many"), "Invalid value for '--episodes'"),
    (("eval",), "Missing option '--task'"),
    (("evl",), "No such command 'evl'. Did you mean 'eval'"),
    (("vla", "train", "--polcy", "x"), "No such option: --polcy"),
])
def test_usage_errors_of_the_parser_are_one_line(args, needle):
    p = run(*args, check=False)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), p.stderr
    assert needle in lines[0] and "--help" in lines[0] and not p.stdout


def test_a_group_without_a_command_prints_its_help():
    p = run("vla", check=False)
    assert p.returncode == 2 and "Commands" in p.stdout and "train" in p.stdout
