"""The Counting, Referential and Imitation tasks: oracle and memoryless rates, and that memory is needed by
design (the current frame's objects do not determine the right subgoal)."""

from dataclasses import replace

import pytest

from robosteer.envs.memtable import MemTableVecEnv
from robosteer.envs.registry import SUITES, get_task, resolve_tasks, split_seeds
from robosteer.errors import RobosteerError
from robosteer.planners import make_planner
from robosteer.rollout import RolloutConfig, rollout

COUNTING = ["PickXtimes", "SwingXtimes", "BinFill"]
CUED = ["PickHighlight", "VideoRepick", "VideoPlaceButton", "VideoPlaceOrder", "MoveCube", "InsertPeg",
        "PatternLock", "RouteStick"]
NEW = COUNTING + ["StopCube"] + CUED


def _walk(task: str, seed: int, transform=None, difficulty=None):
    """The oracle's episode, one decision at a time: (objects the frame shows, oracle subgoal) per decision."""
    env = MemTableVecEnv(task, difficulty, spec_transform=transform)
    env.reset([seed])
    out = []
    while not env.done(0) and len(out) < 40:
        sg = env.oracle_subgoal(0)
        shown = tuple(sorted((a, round(y), round(x)) for a, y, x in env.world.visible_objects(0)))
        out.append((shown, (sg.verb, round(sg.a), round(sg.b))))
        env.step({0: sg})
    return out, env.info(0)["status"]


@pytest.mark.parametrize("task", NEW)
def test_oracle_succeeds_and_memoryless_does_not(task):
    seeds = split_seeds("test", 48)
    oracle = rollout(task, seeds, make_planner("oracle"), RolloutConfig())
    blind = rollout(task, seeds, make_planner("memoryless"), RolloutConfig())
    o = sum(r.success for r in oracle) / len(seeds)
    m = sum(r.success for r in blind) / len(seeds)
    assert o >= 0.7, (task, o)
    assert m <= o - 0.25, (task, o, m)
    assert all(r.valid for r in oracle)


@pytest.mark.parametrize("task", COUNTING)
def test_counting_frames_repeat_with_different_answers(task):
    """Within one episode two decisions show the same objects (cube back on its pad / cubes out of sight)
    but need different subgoals: 'once more' vs 'press the button' is not in the frame."""
    for seed in split_seeds("test", 30):
        steps, _ = _walk(task, seed)
        seen: dict = {}
        for shown, answer in steps:
            if shown in seen and seen[shown][0] != answer[0]:
                return
            seen.setdefault(shown, answer)
    pytest.fail(f"{task}: no two decisions with the same frame objects and different answers")


def test_stopcube_same_frame_different_answer():
    """The cube on the mark: on its N-th arrival the answer is 'press', on the earlier ones 'wait'."""
    for seed in split_seeds("test", 10):
        env = MemTableVecEnv("StopCube")
        env.reset([seed])
        answers = set()
        while not env.done(0):
            sg = env.oracle_subgoal(0)
            if env.world.on_mark[0]:
                answers.add(sg.verb)
            env.step({0: sg})
        if answers == {"move", "press"}:
            return
    pytest.fail("StopCube: the cube on the mark always had the same answer")


def _relabel(spec, j: int, k: int):
    """The same layout with the roles of look-alike objects ``j`` and ``k`` exchanged in the cue (events,
    route points near either object) and in the stages: the scene is identical, the answer is the other
    object."""
    sw = {j: k, k: j}
    pj = (spec.objects[j].y, spec.objects[j].x)
    pk = (spec.objects[k].y, spec.objects[k].x)

    def m(x):
        return sw.get(x, x)

    def mp(p):
        for a, b in ((pj, pk), (pk, pj)):
            if abs(p[0] - a[0]) <= 40 and abs(p[1] - a[1]) <= 40:
                return (p[0] - a[0] + b[0], p[1] - a[1] + b[1])
        return p

    events = {t: tuple(replace(e, a=m(e.a), b=m(e.b), path=tuple(mp(p) for p in e.path)) for e in evs)
              for t, evs in spec.events.items()}
    stages = tuple(replace(s, target=m(s.target), alternatives=tuple((v, m(q)) for v, q in s.alternatives),
                           any_of=tuple(m(q) for q in s.any_of), avoid=tuple(m(q) for q in s.avoid))
                   for s in spec.stages)
    return replace(spec, events=events, stages=stages)


@pytest.mark.parametrize("task", CUED)
def test_cued_tasks_same_frame_different_answer(task):
    """Two episodes with the same layout, cued differently: at the decision the cue is over and the frame
    shows the same objects, but the right subgoal differs."""
    t = get_task(task)
    for seed in split_seeds("test", 20):
        spec = t.spec(seed)
        first = next(s for s in spec.stages if s.verb not in t.oracle_stages)
        tgt = first.target
        twins = [q for q, o in enumerate(spec.objects) if q != tgt and o.kind == spec.objects[tgt].kind
                 and o.color == spec.objects[tgt].color and o.half == spec.objects[tgt].half]
        alts = {q for _, q in first.alternatives}
        twins.sort(key=lambda q: q not in alts)  # prefer a look-alike the task itself offers as the wrong one
        if not twins:
            continue
        other = _relabel(spec, tgt, twins[0])
        a, _ = _walk(task, seed)
        b, _ = _walk(task, seed, transform=lambda sp, other=other: other)
        for (fa, ansa), (fb, ansb) in zip(a, b):
            if ansa != ansb:
                assert fa == fb, (task, seed, fa, fb)
                return
    pytest.fail(f"{task}: found no pair of episodes to compare")


def test_resolve_suites():
    assert resolve_tasks("ButtonUnmask") == ["ButtonUnmask"]
    every = resolve_tasks("suite:all")
    assert len(every) == len(set(every)) and set(NEW) <= set(every)
    assert [get_task(n).suite for n in every] == sorted((get_task(n).suite for n in every), key=SUITES.index)
    assert resolve_tasks("suite:counting") == COUNTING + ["StopCube"]
    assert len(every) == 16
    with pytest.raises(RobosteerError, match="unknown suite 'countng'.*counting"):
        resolve_tasks("suite:countng")
    with pytest.raises(RobosteerError, match="unknown task"):
        resolve_tasks("PickXtime")


def test_strict_tasks_fail_on_early_press_and_wrong_button():
    # pressing the button before the repetitions are done ends the episode
    env = MemTableVecEnv("PickXtimes")
    env.reset([5])
    w = env.world
    button = next(j for j, o in enumerate(w.specs[0].objects) if o.kind == 3)
    from robosteer.coords import Subgoal

    env.step({0: Subgoal("press", "button", *w.pos[0, button], "pixel")})
    assert env.info(0)["status"] == "fail" and w.reason[0] == "pressed too early"
    env = MemTableVecEnv("PatternLock")
    env.reset([5])
    w = env.world
    wrong = next(j for j in range(9) if j != w.specs[0].stages[0].target)
    env.step({0: Subgoal("press", "button", *w.pos[0, wrong], "pixel")})
    assert w.reason[0] == "wrong button"


def test_every_task_renders():
    from robosteer.envs.memtable.render import render

    for task in resolve_tasks("suite:all"):
        env = MemTableVecEnv(task)
        env.reset([1, 2])
        img = render(env.world)
        assert img.shape == (2, 256, 256, 3) and img.std() > 5


def test_suite_sft_rows_and_suite_rl(tmp_path):
    """SFT rows for every task of the suite parse under the output contract and name only verbs and objects
    the grammar allows; GRPO on a suite draws a task per group and logs its steps."""
    import json

    from robosteer.planners.contract import parse_output
    from robosteer.planners.grammar import OBJECTS, VERBS
    from robosteer.planners.tiny import TinyConfig, TinyPlanner
    from robosteer.rl.config import RLConfig
    from robosteer.rl.trainer import train_rl
    from robosteer.sft.dataset import build_dataset, load_dataset

    tasks = resolve_tasks("suite:all")
    build_dataset(tmp_path / "data", tuple(tasks), episodes_per_task=2, val_episodes_per_task=1)
    ds = load_dataset(tmp_path / "data")
    assert set(ds.manifest["counts"]["train"]["per_task"]) == set(tasks)
    assert all(ds.manifest["counts"]["train"]["per_task"][t] > 0 for t in tasks)
    for r in ds.train.rows:
        p = parse_output(r.target, max(1, max(json.loads(r.target)["keyframe_positions"], default=1)))
        assert p.valid, r.target
        assert p.subgoal.verb in VERBS and " " + p.subgoal.obj in OBJECTS, r.target
    init = tmp_path / "init"
    TinyPlanner(TinyConfig(d_model=32, n_layers=1, n_heads=2, constrained=True, max_new_tokens=40)).save(init)
    cfg = RLConfig(init=f"ckpt:{init}", task="suite:counting,PatternLock", steps=1, group_size=2,
                   groups_per_step=3, max_groups_drawn=6, eval_every=1, eval_episodes=5, device="cpu")
    out = train_rl(cfg, tmp_path / "rl")
    assert out["step"] == 1 and "eval/success" in out
    with pytest.raises(RobosteerError, match="unknown suite"):
        RLConfig(init="x", task="suite:cnt").check()
