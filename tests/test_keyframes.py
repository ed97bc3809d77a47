import pytest

from robosteer.memory import KeyframeBuffer, MemoryMode, MemoryState


def test_clusters_split_where_gap_exceeds_merge_distance():
    b = KeyframeBuffer(merge_distance=8)
    b.nominate([3, 5, 4, 30, 31, 12])  # 3,4,5 and 12 are within 8 of each other; 30, 31 far away
    assert b.clusters() == [[3, 4, 5, 12], [30, 31]]
    assert b.representatives() == [4, 30]  # median_low of [3,4,5,12] is 4; of [30,31] is 30


def test_gap_equal_to_merge_distance_merges():
    b = KeyframeBuffer(merge_distance=8)
    b.nominate([0, 8, 17])
    assert b.clusters() == [[0, 8], [17]]


def test_duplicates_count_in_median_low():
    b = KeyframeBuffer(merge_distance=2)
    b.nominate([10, 10, 10, 11, 12])
    assert b.representatives() == [10]
    b2 = KeyframeBuffer(merge_distance=2)
    b2.nominate([10, 11, 12, 12, 12])
    assert b2.representatives() == [12]


def test_capacity_keeps_last_representatives():
    b = KeyframeBuffer(merge_distance=0, capacity=3)
    b.nominate([1, 5, 9, 13, 17])
    assert b.keyframes() == [9, 13, 17]


def test_window_frames_are_excluded_after_capacity():
    b = KeyframeBuffer(merge_distance=0, capacity=3)
    b.nominate([1, 5, 9, 13])
    # last three reps are 5, 9, 13; 13 is in the window -> not repeated in the buffer
    assert b.keyframes(exclude=[12, 13, 14]) == [5, 9]


def test_reset_and_validation():
    b = KeyframeBuffer()
    b.nominate([1, 2])
    b.reset()
    assert b.keyframes() == [] and b.clusters() == []
    with pytest.raises(ValueError):
        b.nominate([-1])
    with pytest.raises(ValueError):
        KeyframeBuffer(capacity=0)


def _state(mode):
    m = MemoryState(MemoryMode(mode), recent_frames=4)
    for i in range(10):
        m.observe(i)
    return m


def test_standard_buffer_persists_across_decisions():
    m = _state("standard")
    kf, win = m.view()
    assert win == [6, 7, 8, 9] and kf == []
    assert m.nominate([1, 2], win) == [6, 7]
    for i in range(10, 20):
        m.observe(i)
    kf, win = m.view()
    assert win == [16, 17, 18, 19] and kf == [6]  # cluster {6, 7} -> median_low 6


def test_reset_mode_clears_buffer_at_each_decision():
    m = _state("reset")
    _, win = m.view()
    m.nominate([1], win)
    m.observe(10)
    kf, _ = m.view()
    assert kf == []


def test_no_fifo_and_none_show_only_the_current_frame():
    m = _state("no_fifo")
    kf, win = m.view()
    assert win == [9]
    assert m.nominate([1, 2], win) == [9]  # position 2 is outside the one-frame window
    m.observe(30)
    assert m.view() == ([9], [30])
    n = _state("none")
    _, win = n.view()
    assert n.nominate([1], win) == [] and n.view() == ([], [9])


def test_memory_mode_parse_accepts_dashes_and_suggests():
    from robosteer.errors import RobosteerError

    assert MemoryMode.parse("no-fifo") is MemoryMode.no_fifo
    with pytest.raises(RobosteerError, match="did you mean 'reset'"):
        MemoryMode.parse("rest")
