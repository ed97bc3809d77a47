"""The GPU training loop's levers, checked on the CPU through the same code: the tiny planner's on-device decode
(eager here, a CUDA graph on CUDA), env worker processes, drawing the DAPO budget at once, and a run with all of
them resumed to the uninterrupted result."""

from __future__ import annotations

import os
import signal

import pytest
import torch

from robosteer.errors import RobosteerError


@pytest.fixture(scope="module")
def warm(tmp_path_factory):
    from robosteer.planners.tiny import TinyConfig, TinyPlanner

    d = tmp_path_factory.mktemp("gpu-loop") / "init"
    TinyPlanner(TinyConfig(d_model=32, n_layers=1, n_heads=2, constrained=True, max_new_tokens=40)).save(d)
    return d


@pytest.fixture(scope="module")
def requests(warm):
    """Every planner call of six sampled PatternLock episodes (several stages, windows and keyframes)."""
    from robosteer.planners.base import load_planner
    from robosteer.rollout import RolloutConfig, rollout

    rec: list = []
    rollout("PatternLock", [3, 3, 4, 5, 6, 7], load_planner(str(warm)), RolloutConfig(sample=True, temperature=1.5),
            "easy", record=rec, sample_seeds=[20, 21, 22, 23, 24, 25])
    reqs = [r for ep in rec for r, _ in ep]
    assert len(reqs) >= 12
    return reqs


@pytest.mark.parametrize("constrained", [True, False])
@pytest.mark.parametrize("sample", [False, True])
def test_graph_decode_matches_the_host_loop(warm, requests, constrained, sample):
    from robosteer.planners.base import load_planner

    pl = load_planner(str(warm))
    pl.cfg.constrained = constrained
    seeds = list(range(100, 100 + len(requests))) if sample else None
    pl.graph_decode = "never"
    host = pl.generate(requests, sample=sample, temperature=1.3, seeds=seeds)
    pl.graph_decode = "always"
    dev = pl.generate(requests, sample=sample, temperature=1.3, seeds=seeds)
    assert pl._graph().allocations >= 1  # the device decode ran
    assert [c.token_ids for c in dev] == [c.token_ids for c in host]
    assert [c.text for c in dev] == [c.text for c in host]
    for a, b in zip(host, dev):
        assert a.logprobs == pytest.approx(b.logprobs, abs=1e-4)
    if not constrained:  # an untrained unconstrained model also runs to the budget: the rows end in both ways
        assert {len(c.token_ids) for c in dev} != {1}


def test_graph_decode_batched_equals_alone_and_reuses_its_buffers(warm, requests):
    from robosteer.planners.base import load_planner

    pl = load_planner(str(warm))
    pl.graph_decode = "always"
    batch = requests[:5]  # padded to a bucket of 8 rows
    seeds = [7, 8, 9, 10, 11]
    together = pl.generate(batch, sample=True, temperature=1.5, seeds=seeds)
    g = pl._graph()
    assert g._state["tok"].shape[0] == 8
    for r, s, c in zip(batch, seeds, together):
        alone = pl.generate([r], sample=True, temperature=1.5, seeds=[s])[0]
        assert alone.token_ids == c.token_ids
    built = g.allocations
    pl.generate(batch, sample=True, temperature=1.5, seeds=seeds)
    assert g.allocations == built  # the same shapes: the kept state is reused


def test_the_reference_copy_leaves_the_decode_state_behind(warm, requests):
    from robosteer.planners.base import load_planner

    pl = load_planner(str(warm))
    pl.graph_decode = "always"
    pl.generate(requests[:2])
    ref = pl.reference()
    assert "_graph_decode" in pl.__dict__ and "_graph_decode" not in ref.__dict__
    with pytest.raises(RobosteerError, match="graph_decode must be"):
        pl.graph_decode = "sometimes"
        pl.generate(requests[:1])


@pytest.mark.parametrize("cohorts", [1, 2])
def test_process_rollout_equals_the_local_one_with_pooled_frames(warm, cohorts):
    from robosteer.planners.base import load_planner
    from robosteer.rollout import RolloutConfig, RolloutStats, rollout

    pl = load_planner(str(warm))
    seeds, ss = [3, 3, 4, 5, 6], [30, 31, 32, 33, 34]
    out = {}
    for procs in (0, 2):
        rec: list = []
        stats = RolloutStats()
        res = rollout("PatternLock", seeds, pl, RolloutConfig(sample=True, temperature=1.5, procs=procs,
                                                                cohorts=cohorts), "easy",
                      stats=stats, record=rec, sample_seeds=ss)
        out[procs] = ([(r.seed, r.progress, r.success, r.steps, r.status) for r in res],
                      [[c.token_ids for _, c in ep] for ep in rec], stats.env_steps, rec)
    assert out[0][:3] == out[2][:3]
    if cohorts == 2:  # the halves took turns: more, smaller planner calls than rounds of the whole batch
        assert stats.planner_calls > max(len(ep) for ep in out[2][3])
    assert out[2][2] > 0
    local_frame, sent_frame = out[0][3][0][1][0].window[-1], out[2][3][0][1][0].window[-1]
    assert local_frame.image.shape[0] == 256 and sent_frame.image.shape[0] == 64  # pooled in the worker
    assert (pl._patches([local_frame]) == pl._patches([sent_frame])).all()


@pytest.mark.parametrize("frame_size", [None, 64])
def test_kept_frames_and_videos_cross_from_the_workers_once(frame_size):
    """A finished episode's video (without record_every: its kept frames in time order) comes back as the
    same frame objects as its kept frames, not a second full-size copy of each."""
    import pickle

    from robosteer.planners.scripted import OraclePlanner
    from robosteer.rollout import RolloutConfig, rollout
    from robosteer.rollout.group import EpisodeGroup
    from robosteer.rollout.pool import _Packer

    seeds = [3, 4, 5]
    cfg = RolloutConfig(frame_size=frame_size)
    here = rollout("ButtonUnmaskSwap", seeds, OraclePlanner(), cfg, keep_frames=True)
    there = rollout("ButtonUnmaskSwap", seeds, OraclePlanner(), RolloutConfig(frame_size=frame_size, procs=2),
                    keep_frames=True)
    for a, b in zip(here, there):
        assert (a.seed, a.progress, a.steps) == (b.seed, b.progress, b.steps)
        assert [f.t for f in a.video] == [f.t for f in b.video] and len(b.video) == len(b.frames) > 0
        kept = {id(f) for f in b.frames.values()}
        assert all(id(f) in kept for f in b.video)  # the video's frames are the kept ones
        for f in b.video:
            want = next(g for g in a.video if g.t == f.t).image
            assert f.image.shape[0] == (frame_size or 256)
            if frame_size is None:
                assert (f.image == want).all()
    # what a worker sends for a finished episode: each frame once (a second copy would double the bytes)
    group = EpisodeGroup("ButtonUnmaskSwap", [3], RolloutConfig(), None, True, None, None, True)
    packer, answers, sent = _Packer(None), {}, 0
    while True:
        group.answer(answers)
        reqs, finished = group.requests(), group.take_finished()
        msg = packer.pack(reqs, finished)
        sent += len(pickle.dumps(msg))
        if not reqs:
            break
        from robosteer.rollout.group import RolloutStats, answer_round

        answers = answer_round(OraclePlanner(), reqs, RolloutConfig(), RolloutStats(), None)
    (_, res), = finished
    images = sum(f.image.nbytes for f in res.frames.values())
    assert sent < 1.2 * images


def test_a_dead_env_worker_stops_the_rollout_in_one_line(warm):
    from robosteer.planners.base import load_planner
    from robosteer.rollout import RolloutConfig, rollout
    from robosteer.rollout.pool import env_processes

    pl = load_planner(str(warm))
    cfg = RolloutConfig(sample=True, temperature=1.5, procs=2)
    killed = []

    def kill(_res):
        if not killed:
            pid = env_processes(2).procs[1].pid
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    with pytest.raises(RobosteerError) as e:
        rollout("PatternLock", list(range(8)), pl, cfg, "easy", on_done=kill, sample_seeds=list(range(8)))
    msg = str(e.value)
    assert "\n" not in msg and "died" in msg and str(killed[0]) in msg
    res = rollout("PatternLock", [3], pl, cfg, "easy", sample_seeds=[1])  # a fresh pool serves the next rollout
    assert len(res) == 1


def _cfg(warm, **kw):
    from robosteer.rl.config import RLConfig

    base = dict(init=f"ckpt:{warm}", task="PatternLock", difficulty="easy", temperature=1.5, steps=2, group_size=4,
                groups_per_step=2, max_groups_drawn=6, eval_every=0, save_every=1, device="cpu", lr=1e-3)
    base.update(kw)
    return RLConfig(**base)


def test_draw_all_draws_the_budget_and_keeps_the_first_informative_groups(warm):
    from robosteer.planners.base import load_planner
    from robosteer.rl.trainer import collect_groups

    pl = load_planner(str(warm))
    cfg = _cfg(warm, draw_all=True, groups_per_step=1)
    kept, info = collect_groups(pl, cfg, 0)  # step 0 of seed 0 draws two mixed groups
    assert info["groups_drawn"] == 6  # the whole budget, in one batch
    groups = [info["rewards"][i : i + 4] for i in range(0, 24, 4)]
    informative = [g for g in groups if len(set(g)) > 1]
    assert len(informative) >= 2, "the test needs two mixed groups"
    assert info["groups_kept"] == len(kept) == 1
    assert [round(r, 4) for r in kept[0].rewards] == informative[0]


def test_a_run_with_every_lever_resumes_to_the_uninterrupted_result(warm, tmp_path, monkeypatch):
    from robosteer.planners.base import load_planner
    from robosteer.planners.tiny import TinyPlanner
    from robosteer.rl.trainer import train_rl

    monkeypatch.setattr(TinyPlanner, "graph_decode", "always")
    levers = dict(draw_all=True, procs=2, steps=3, seed=2)
    train_rl(_cfg(warm, **levers), tmp_path / "full")
    train_rl(_cfg(warm, **levers), tmp_path / "cut", stop_after=1)
    train_rl(_cfg(warm, **levers), tmp_path / "cut", resume=True)
    import json

    ma = [json.loads(x) for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    mb = [json.loads(x) for x in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert sum(m["optimizer_stepped"] for m in ma[1:]) >= 1  # it learned after the cut
    assert all(m["groups_drawn"] == 6 for m in ma)
    a = load_planner(str(tmp_path / "full" / "last")).model.state_dict()
    b = load_planner(str(tmp_path / "cut" / "last")).model.state_dict()
    w = load_planner(str(warm)).model.state_dict()
    assert any(not torch.equal(a[k], w[k]) for k in a)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [m["rewards"] for m in ma] == [m["rewards"] for m in mb]


def test_the_sft_build_in_worker_processes_writes_the_same_dataset(tmp_path):
    from robosteer.sft.dataset import build_dataset

    a = build_dataset(tmp_path / "here", episodes_per_task=6, val_episodes_per_task=2)
    b = build_dataset(tmp_path / "procs", episodes_per_task=6, val_episodes_per_task=2, procs=2)
    assert a["counts"]["train"]["swap_free_rows"] > 0  # the curriculum's transform travelled to the workers
    assert a["sha256"] == b["sha256"] and a["counts"] == b["counts"]
