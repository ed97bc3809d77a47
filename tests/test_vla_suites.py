"""Goal suites: MemTable-Goal's split through the suite, the MetaWorld suite's split, and suite files."""

import pytest

from robosteer.errors import RobosteerError
from robosteer.envs.suites import MEMTABLE, Suite, get_suite, suite_of


def test_the_memtable_suite_is_memtable_goal():
    from robosteer.envs.memtable.goal import GOAL_TASKS, MAX_TRAIN_STATE, TRAIN_STATES_START, state_seed

    assert MEMTABLE.task_names == tuple(t.name for t in GOAL_TASKS) and MEMTABLE.action_dim == 3
    assert (MEMTABLE.train_start, MEMTABLE.max_train_state) == (TRAIN_STATES_START, MAX_TRAIN_STATE)
    assert MEMTABLE.state_seed(3, 1005) == state_seed(3, 1005) and MEMTABLE.scene_points == 7
    assert MEMTABLE.parse_tasks("press_button,0") == [6, 0] and MEMTABLE.is_eval_state(49)
    assert not MEMTABLE.is_eval_state(TRAIN_STATES_START)
    env = MEMTABLE.make_env([6, 0], [0, 1000])
    assert env.n == 2 and env.scene([0, 1]).shape == (2, 7, 2)


def test_the_metaworld_suite_splits_seeds_and_rejects_unknown_names():
    pytest.importorskip("metaworld")
    s = get_suite("metaworld", tasks=("button-press-v3", "drawer-close-v3"))
    assert s.task_names == ("button-press-v3", "drawer-close-v3") and s.instructions[1] == "drawer close"
    assert s.action_dim == 4 and s.scene_points == 3
    assert s.n_eval_states == 50 and s.train_start == 50 and s.max_train_state < s.val_start
    assert s.parse_tasks("") == [0, 1] and s.parse_tasks("drawer-close-v3") == [1]
    seeds = {s.state_seed(t, x) for t in (0, 1) for x in range(0, 1000, 7)}
    assert len(seeds) == 2 * len(range(0, 1000, 7))  # distinct per (task, state)
    with pytest.raises(RobosteerError, match="not in this suite"):
        s.parse_tasks("door-open-v3")
    with pytest.raises(RobosteerError, match="unknown initial state"):
        s.check_state(1000)
    with pytest.raises(RobosteerError, match="did you mean 'button-press-v3'"):
        get_suite("metaworld", tasks=("button-pres-v3",))
    with pytest.raises(RobosteerError, match="camera"):
        get_suite("metaworld", camera="top")


def test_suite_files_round_trip_and_bad_ones_fail_in_one_line(tmp_path):
    assert suite_of(tmp_path).name == "memtable"  # a folder without suite.json: MemTable-Goal's policy
    Suite().save(tmp_path)
    assert suite_of(tmp_path).task_names == MEMTABLE.task_names
    (tmp_path / "suite.json").write_text("{not json")
    with pytest.raises(RobosteerError, match="not a suite file"):
        suite_of(tmp_path)
    with pytest.raises(RobosteerError, match="unknown suite 'libero'"):
        get_suite("libero")


def test_the_cloning_hold_out_states_sit_where_the_suites_say():
    mt = MEMTABLE
    assert (mt.train_start, mt.val_start, mt.max_train_state) == (1000, 501_000, 625_999)
    assert mt.train_start <= mt.val_start and mt.val_start + 49 <= mt.max_train_state  # inside GRPO's range
    assert "inside GRPO's range" in type(mt).max_train_state.__doc__
