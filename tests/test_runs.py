"""Every run folder says how it was made: run.json, one entry per invocation, written by runs.py for every
trainer; a resumed run with another process count or library version is said in one line and goes on."""

import json

import pytest
import torch


@pytest.fixture(scope="module")
def init(tmp_path_factory):
    from robosteer.planners.tiny import TinyConfig, TinyPlanner

    d = tmp_path_factory.mktemp("prov") / "init"
    TinyPlanner(TinyConfig(d_model=32, n_layers=1, n_heads=2, constrained=True, max_new_tokens=40)).save(d)
    return d


def _cfg(init):
    from robosteer.rl.config import RLConfig

    return RLConfig(init=f"ckpt:{init}", task="ButtonUnmaskSwap", steps=2, group_size=2, groups_per_step=1,
                    eval_every=0, save_every=1, device="cpu")


def test_each_invocation_of_a_run_is_recorded_with_what_decides_its_result(init, tmp_path):
    from robosteer.rl.trainer import train_rl
    from robosteer.runs import read_record

    run = tmp_path / "r"
    train_rl(_cfg(init), run, stop_after=1)
    train_rl(_cfg(init), run, resume=True)
    first, second = read_record(run)
    assert (first["start_step"], first["end_step"], second["start_step"], second["end_step"]) == (0, 1, 1, 2)
    for inv in (first, second):
        assert inv["libraries"]["torch"] == torch.__version__ and inv["robosteer"]
        assert inv["device"] == "cpu" and inv["device_name"] and inv["world_size"] == 1
        assert inv["threads"] == torch.get_num_threads() and inv["wall_s"] >= 0 and inv["ended"] >= inv["started"]
        assert inv["command"]  # the command line that ran (here: pytest's)
        git = inv["git"]  # a checkout: its commit and whether tracked files differ; None outside one
        assert git is None or (len(git["commit"]) == 40 and isinstance(git["dirty"], bool))


def test_resuming_with_other_processes_or_libraries_says_so_in_one_line(init, tmp_path, capsys):
    from robosteer.rl.trainer import train_rl
    from robosteer.runs import read_record

    run = tmp_path / "r"
    train_rl(_cfg(init), run, stop_after=1)
    rec = json.loads((run / "run.json").read_text())
    rec["invocations"][-1].update(world_size=2)
    rec["invocations"][-1]["libraries"]["torch"] = "0.0"
    (run / "run.json").write_text(json.dumps(rec))
    capsys.readouterr()
    out = train_rl(_cfg(init), run, resume=True)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("note:")]
    assert out["step"] == 2 and len(err) == 1, err  # it went on to the end
    assert "continues with 1 process (it ran with 2)" in err[0] and f"torch {torch.__version__} (it ran with 0.0)" in err[0]
    assert len(read_record(run)) == 2


def test_a_damaged_record_costs_its_history_not_the_run(init, tmp_path):
    from robosteer.rl.trainer import train_rl
    from robosteer.runs import read_record

    run = tmp_path / "r"
    train_rl(_cfg(init), run, stop_after=1)
    (run / "run.json").write_text("{not json")
    train_rl(_cfg(init), run, resume=True)
    (only,) = read_record(run)
    assert only["start_step"] == 1 and only["end_step"] == 2


def test_command_line_names_the_entry_point(monkeypatch):
    from robosteer.runs import command_line

    monkeypatch.setattr("sys.argv", ["/x/.venv/bin/robosteer", "train", "--out", "runs/a b"])
    assert command_line() == "robosteer train --out 'runs/a b'"


def test_progress_off_a_terminal_is_one_summary_line_and_no_carriage_returns(capsys):
    from robosteer.progress import Bar

    with Bar(5, "vla eval", "ep", terminal=False) as bar:
        for _ in range(5):
            bar.update(1)
        bar.set_postfix(loss="0.123")
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert len(lines) == 1 and lines[0].startswith("vla eval: 5/5 ep in ") and lines[0].endswith("; loss 0.123")
    assert "\r" not in out + err and not err
    try:  # a stage that fails says nothing more than its error
        with Bar(3, "video eval", "ep", terminal=False) as bar:
            raise ValueError("boom")
    except ValueError:
        pass
    assert capsys.readouterr() == ("", "")


def test_no_module_imports_tqdm():
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "src" / "robosteer"
    assert not [p for p in src.rglob("*.py") if "tqdm" in p.read_text()]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the machine without CUDA")
@pytest.mark.parametrize("args", [("train", "--init", "ckpt:x"), ("sft", "train", "--data", "x"),
                                  ("video", "train", "--preset", "quick")])
def test_cuda_asked_for_without_cuda_is_one_line_and_writes_nothing(tmp_path, args):
    import subprocess
    import sys

    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "robosteer", *args, "--out", str(out), "--device", "cuda"],
                       capture_output=True, text=True, timeout=120)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "no CUDA device; use --device cpu" in lines[0], p.stderr
    assert not out.exists()
