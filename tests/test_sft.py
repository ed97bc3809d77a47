import json

import numpy as np
import pytest
import torch

from robosteer.coords import parse_subgoal
from robosteer.errors import RobosteerError
from robosteer.sft.dataset import build_dataset, load_dataset
from robosteer.sft.config import preset
from robosteer.sft.trainer import train_sft


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("sft") / "data"
    build_dataset(d, ("ButtonUnmask", "ButtonUnmaskSwap"), episodes_per_task=24, val_episodes_per_task=4)
    return d


def test_dataset_rows_and_manifest(data):
    ds = load_dataset(data)
    man = ds.manifest
    assert man["counts"]["train"]["rows"] == len(ds.train.rows)
    per = man["counts"]["train"]["per_task"]
    assert per["ButtonUnmask"] == 24 and 40 <= per["ButtonUnmaskSwap"] <= 48  # two picks (slips end some early)
    assert ds.train.frames.shape[1:] == (64, 64, 3)
    swap_rows = [r for r in ds.train.rows if r.task == "ButtonUnmaskSwap" and r.decision == 1]
    assert swap_rows and all(r.keyframes for r in swap_rows)  # the second pick sees the oracle's buffer
    first = [r for r in ds.train.rows if r.decision == 0]
    assert all(r.positions for r in first)  # reveal frames are nominated at the first pick
    for r in ds.train.rows:
        sg = parse_subgoal(json.loads(r.target)["current_subtask"], "qwen")
        assert [sg.a, sg.b] == r.qwen_xy and 0 <= sg.a <= 1000 and 0 <= sg.b <= 1000


def test_dataset_coordinates_are_qwen_of_the_oracle_pixel_target():
    from robosteer.coords import to_qwen_xy
    from robosteer.envs.memtable import MemTableVecEnv

    env = MemTableVecEnv("ButtonUnmask")
    env.reset([0])
    env.step({0: env.oracle_subgoal(0)})  # press (oracle stage)
    y, x = env.oracle_subgoal(0).pixel_yx
    import tempfile

    with tempfile.TemporaryDirectory() as t:
        build_dataset(f"{t}/d", ("ButtonUnmask",), episodes_per_task=1, val_episodes_per_task=0, first_seed=0)
        row = load_dataset(f"{t}/d").train.rows[0]
    assert row.qwen_xy == list(to_qwen_xy(y, x))


def test_dataset_errors(data, tmp_path):
    with pytest.raises(RobosteerError, match="not empty"):
        build_dataset(data, ("ButtonUnmask",))
    with pytest.raises(RobosteerError, match="missing manifest"):
        load_dataset(tmp_path)
    (tmp_path / "bad").mkdir()
    bad = tmp_path / "bad"
    import shutil

    shutil.copytree(data, bad / "d")
    with open(bad / "d" / "train" / "rows.jsonl", "a") as fh:
        fh.write("\n")
    with pytest.raises(RobosteerError, match="checksum"):
        load_dataset(bad / "d")


def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_sft_loss_falls_on_a_tiny_dataset(data, tmp_path):
    # temporal attention off: this checks the SFT machinery in CI time, not the architecture
    cfg = preset("quick", data=str(data), steps=60, eval_every=60, save_every=60,
                 tiny={"temporal_attention": False})
    res = train_sft(cfg, tmp_path / "run")
    m = _metrics(tmp_path / "run")
    first = np.mean([x["train/loss"] for x in m[:5]])
    last = np.mean([x["train/loss"] for x in m[-5:]])
    assert last < 0.35 * first
    assert res["eval/valid_rate"] > 0.5  # well-formed JSON on held-out val rows after 60 steps
    assert (tmp_path / "run" / "last" / "model.safetensors").exists()


def test_resume_reproduces_the_uninterrupted_run(data, tmp_path):
    cfg = preset("quick", data=str(data), steps=8, eval_every=4, save_every=4, batch_size=8)
    train_sft(cfg, tmp_path / "full")
    train_sft(cfg, tmp_path / "cut", stop_after=6)  # "killed" after step 6; last checkpoint is step 4
    train_sft(cfg, tmp_path / "cut", resume=True)
    from safetensors.torch import load_file

    wa = load_file(str(tmp_path / "full" / "last" / "model.safetensors"))
    wb = load_file(str(tmp_path / "cut" / "last" / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    ma, mb = _metrics(tmp_path / "full"), _metrics(tmp_path / "cut")
    assert [x["step"] for x in mb] == list(range(1, 9))
    assert [x["train/loss"] for x in ma] == [x["train/loss"] for x in mb]


def test_resume_with_a_different_config_is_refused(data, tmp_path):
    cfg = preset("quick", data=str(data), steps=4, save_every=4, eval_every=4, batch_size=8)
    train_sft(cfg, tmp_path / "r")
    other = preset("quick", data=str(data), steps=4, save_every=4, eval_every=4, batch_size=8, lr=1e-4)
    with pytest.raises(RobosteerError, match="config differs .* lr"):
        train_sft(other, tmp_path / "r", resume=True)
    with pytest.raises(RobosteerError, match="already holds a run"):
        train_sft(cfg, tmp_path / "r")


def test_without_swaps_keeps_the_timing_and_leaves_the_containers_in_place():
    from robosteer.envs.memtable import MemTableVecEnv
    from robosteer.envs.memtable.spec import without_swaps
    from robosteer.envs.registry import get_task

    spec = get_task("ButtonUnmaskSwap").spec(3, "medium")
    still = without_swaps(spec)
    swaps = [e for evs in spec.events.values() for e in evs if e.kind == "swap"]
    assert swaps and not [e for evs in still.events.values() for e in evs if e.kind == "swap"]
    assert sum(e.steps for evs in still.events.values() for e in evs) == sum(
        e.steps for evs in spec.events.values() for e in evs)  # same durations: waits in place of swaps

    env = MemTableVecEnv("ButtonUnmaskSwap", "medium", spec_transform=without_swaps)
    env.reset([3])
    start = env.world.pos[0].copy()
    while env.info(0)["stage"] < 3 and not env.done(0):
        env.step({0: env.oracle_subgoal(0)})
    assert env.info(0)["stage"] == 3  # at the second pick, after put-back and the (removed) swap
    target = env.world.specs[0].stages[3].target
    assert np.allclose(env.world.pos[0, target], start[target])  # the second cube's container never moved


def test_swap_free_curriculum_marks_train_rows_of_swap_tasks_only(tmp_path):
    build_dataset(tmp_path / "c", ("ButtonUnmask", "ButtonUnmaskSwap"), episodes_per_task=16,
                  val_episodes_per_task=4, swap_free=0.5)
    ds = load_dataset(tmp_path / "c")
    marked = [r for r in ds.train.rows if r.variant == "swap-free"]
    assert marked and all(r.task == "ButtonUnmaskSwap" for r in marked)
    assert 0 < len({r.seed for r in marked}) < 16  # about half of the 16 episodes
    assert not [r for r in ds.val.rows if r.variant]  # validation is the task as evaluated
    assert ds.manifest["swap_free"] == 0.5
    assert ds.manifest["counts"]["train"]["swap_free_rows"] == len(marked)
    with pytest.raises(RobosteerError, match="swap-free"):
        build_dataset(tmp_path / "bad", ("ButtonUnmaskSwap",), episodes_per_task=1, swap_free=1.5)


def test_device_names_are_checked():
    from robosteer.runs import resolve_device

    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(RobosteerError, match="unknown device"):
        resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(RobosteerError, match="no CUDA"):
            resolve_device("cuda")


def test_balanced_batches_draw_every_task_equally_and_deterministically():
    from collections import Counter

    from robosteer.sft.trainer import balanced_indices

    tasks = np.array(["StopCube"] * 90 + ["ButtonUnmask"] * 10)
    idx = np.concatenate([balanced_indices(tasks, 10, 0, s) for s in range(10)])  # one epoch
    assert Counter(tasks[idx].tolist()) == {"StopCube": 50, "ButtonUnmask": 50}
    assert np.array_equal(balanced_indices(tasks, 10, 0, 3), balanced_indices(tasks, 10, 0, 3))
    assert not np.array_equal(balanced_indices(tasks, 10, 0, 3), balanced_indices(tasks, 10, 1, 3))


def test_sft_init_continues_from_a_checkpoint(data, tmp_path):
    """--init starts from the checkpoint's weights and model config (a curriculum: Permanence, then a suite)."""
    cfg = preset("quick", data=str(data), steps=30, eval_every=30, save_every=30, tiny={"temporal_attention": False})
    train_sft(cfg, tmp_path / "a")
    first = _metrics(tmp_path / "a")
    cont = preset("quick", data=str(data), steps=2, eval_every=2, save_every=2, init=f"ckpt:{tmp_path / 'a' / 'last'}",
                  tiny={"d_model": 16})  # ignored: the checkpoint's config wins
    train_sft(cont, tmp_path / "b")
    saved = json.loads((tmp_path / "b" / "config.json").read_text())
    assert saved["tiny"]["d_model"] == 64 and saved["tiny"]["temporal_attention"] is False
    again = _metrics(tmp_path / "b")
    assert again[0]["train/loss"] < np.mean([x["train/loss"] for x in first[:3]])  # it did not start from scratch
    with pytest.raises(RobosteerError, match="checkpoint not found"):
        train_sft(preset("quick", data=str(data), steps=2, init="ckpt:/nonexistent"), tmp_path / "c")


def test_the_seed_is_a_training_seed_initialization_and_batch_order():
    """``--seed`` makes an independent run of the recipe: another initialization and another batch order;
    ``--tiny seed=`` still sets the initialization apart."""
    from robosteer.sft.config import preset
    from robosteer.sft.trainer import batch_indices, new_planner

    a, b = preset("quick"), preset("quick", seed=3)
    assert (a.seed, a.tiny.seed) == (0, 0) and (b.seed, b.tiny.seed) == (3, 3)
    assert preset("quick", seed=3, tiny={"seed": 7}).tiny.seed == 7
    wa, wb = (new_planner(c).model.head.weight for c in (a, b))
    assert not torch.equal(wa, wb)
    assert torch.equal(wa, new_planner(preset("quick")).model.head.weight)  # the same seed, the same start
    assert not np.array_equal(batch_indices(1000, 16, a.seed, 0), batch_indices(1000, 16, b.seed, 0))


def test_a_run_trained_until_a_saved_step_has_the_full_schedules_checkpoint_there(data, tmp_path):
    """The study stops its SFT run at the step RL starts from: that checkpoint equals the one an uninterrupted
    run of the whole schedule saves at that step, a cut run resumes to it (not past it), a rerun skips it."""
    from safetensors.torch import load_file

    from robosteer.runs import last_step, train_or_resume

    cfg = preset("quick", data=str(data), steps=12, eval_every=4, save_every=4, batch_size=8)
    train_sft(cfg, tmp_path / "full")
    train_sft(cfg, tmp_path / "cut", stop_after=6)  # last checkpoint: step 4
    assert train_or_resume(train_sft, cfg, tmp_path / "cut", 12, until=8)["step"] == 8
    assert train_or_resume(train_sft, cfg, tmp_path / "fresh", 12, until=8)["step"] == 8
    assert train_or_resume(train_sft, cfg, tmp_path / "fresh", 12, until=8) is None
    want = load_file(str(tmp_path / "full" / "checkpoints" / "000008" / "model.safetensors"))
    for run in ("cut", "fresh"):
        assert last_step(tmp_path / run) == 8
        got = load_file(str(tmp_path / run / "last" / "model.safetensors"))
        assert all(torch.equal(want[k], got[k]) for k in want)
        assert [x["step"] for x in _metrics(tmp_path / run)] == list(range(1, 9))
