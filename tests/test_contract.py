import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from robosteer.planners import format_output, parse_output


@pytest.mark.parametrize(
    "text,kind",
    [
        ('{"current_subtask": "pick container at <551, 539>", "keyframe_positions": [3, 7]}', "valid"),
        ('{"current_subtask": "pick container at <551, 539>", "keyframe_positions": []}', "valid"),
        ("pick container at <551, 539>", "not_json"),
        ('{"current_subtask": "pick container at <551, 539>"', "not_json"),
        ('{"current_subtask": "pick container at <551, 539>"}', "missing_field"),
        ("[1, 2]", "missing_field"),
        ('{"current_subtask": 5, "keyframe_positions": []}', "bad_type"),
        ('{"current_subtask": "x", "keyframe_positions": [true]}', "bad_type"),
        ('{"current_subtask": "pick container at <1551, 539>", "keyframe_positions": []}', "bad_coordinate"),
        ('{"current_subtask": "grab the green container", "keyframe_positions": []}', "bad_coordinate"),
        ('{"current_subtask": "pick container at <551, 539>", "keyframe_positions": [0]}', "bad_position"),
        ('{"current_subtask": "pick container at <551, 539>", "keyframe_positions": [9]}', "bad_position"),
    ],
)
def test_classification(text, kind):
    out = parse_output(text, window_len=8)
    assert out.kind == kind and out.valid == (kind == "valid")


def test_roundtrip():
    text = format_output("pick container at <551, 539>", [3, 7])
    assert json.loads(text) == {"current_subtask": "pick container at <551, 539>", "keyframe_positions": [3, 7]}
    out = parse_output(text, 8)
    assert out.positions == (3, 7) and out.subgoal.a == 551 and out.subgoal.space == "qwen"


@given(st.one_of(st.text(max_size=80), st.recursive(st.none() | st.integers() | st.text(max_size=10),
                                                     lambda c: st.lists(c) | st.dictionaries(st.text(max_size=8), c),
                                                     max_leaves=10).map(json.dumps)))
def test_parser_never_raises(text):
    out = parse_output(text, window_len=8)
    assert out.valid or out.kind != "valid"
