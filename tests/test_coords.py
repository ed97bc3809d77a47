import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from robosteer.coords import CoordError, Subgoal, format_subgoal, from_qwen_xy, parse_subgoal, to_qwen_xy


def test_to_qwen_swaps_axes_and_rescales():
    # pixel <y=128, x=64> on 256x256 -> qwen <x=250, y=500>
    assert to_qwen_xy(128, 64) == (250, 500)
    assert to_qwen_xy(0, 0) == (0, 0)
    assert to_qwen_xy(256, 256) == (1000, 1000)
    assert to_qwen_xy(141.056, 138.0) == (539, 551)  # the memory-planner paper's "<551, 539>" example read back


def test_from_qwen_is_inverse():
    assert from_qwen_xy(250, 500) == (128.0, 64.0)
    y, x = from_qwen_xy(*to_qwen_xy(200, 37))
    assert abs(y - 200) <= 0.13 and abs(x - 37) <= 0.13  # rounding to 0..1000 loses at most half a unit


@pytest.mark.parametrize("bad", [(-1, 10), (10, 257), (math.nan, 3)])
def test_out_of_range_pixel_is_an_error_not_a_clamp(bad):
    with pytest.raises(CoordError):
        to_qwen_xy(*bad)


@pytest.mark.parametrize("bad", [(-0.5, 10), (1001, 3)])
def test_out_of_range_qwen_is_an_error(bad):
    with pytest.raises(CoordError):
        from_qwen_xy(*bad)


def test_parse_and_format_both_spaces():
    sg = parse_subgoal("pick container at <551, 539>", space="qwen")
    assert sg == Subgoal("pick", "container", 551, 539, "qwen")
    px = sg.to_space("pixel")
    assert px.pixel_yx == pytest.approx((539 * 0.256, 551 * 0.256))
    assert parse_subgoal("Press Button at < 230 ,45 >").text() == "press button at <230, 45>"
    assert format_subgoal("place", "container", 110.6, 69.2) == "place container at <111, 69>"


@pytest.mark.parametrize(
    "text,space",
    [("pick container", "pixel"), ("pick container at <1, 2, 3>", "pixel"), ("at <1, 2>", "pixel"),
     ("pick container at <300, 20>", "pixel"), ("pick container at <20, 1200>", "qwen"), ("", "qwen")],
)
def test_malformed_or_out_of_range_subgoals_raise(text, space):
    with pytest.raises(CoordError):
        parse_subgoal(text, space=space)


@given(st.text(max_size=60))
def test_parse_subgoal_only_raises_coord_error(text):
    try:
        parse_subgoal(text)
    except CoordError:
        pass
