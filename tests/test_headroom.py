"""What a planner's own samples reach before training: pass@k on the seeds its greedy policy fails, and the
share of informative groups (robosteer.rl.headroom)."""

import math

import numpy as np
import pytest

from robosteer.errors import RobosteerError


def test_pass_at_k_by_hand():
    from robosteer.rl.headroom import pass_at_k

    assert pass_at_k(4, 1, 1) == pytest.approx(0.25)
    assert pass_at_k(4, 1, 2) == pytest.approx(1 - 3 / 6)  # 1 - C(3, 2) / C(4, 2)
    assert pass_at_k(8, 2, 4) == pytest.approx(1 - math.comb(6, 4) / math.comb(8, 4))
    assert pass_at_k(4, 0, 4) == 0.0 and pass_at_k(4, 1, 4) == 1.0 and pass_at_k(4, 3, 2) == 1.0
    with pytest.raises(ValueError):
        pass_at_k(4, 5, 1)


def test_a_deterministic_planner_has_no_headroom():
    """The oracle samples nothing: every sample repeats the greedy episode (the env's noise is the seed's)."""
    from robosteer.planners.base import make_planner
    from robosteer.rl.headroom import headroom

    seeds = list(range(600, 640))
    res = headroom(make_planner("oracle"), "ButtonUnmaskSwap", seeds, [1.0], samples=4, group_size=2)
    (row,) = res["temperatures"]
    assert 0 < len(res["failing"]) < len(seeds)  # slips fail a few seeds
    assert row["sampled_success"] == res["greedy_success"] and row["failing_ever_solved"] == 0.0
    assert row["solved_sampled_failure"] == 0.0 and row["informative_groups_success"] == 0.0
    assert row["per_seed_successes"] == [4 * int(g) for g in res["greedy"]]


def test_headroom_figures_agree_with_the_per_seed_counts(tmp_path):
    from robosteer.planners.tiny import TinyConfig, TinyPlanner
    from robosteer.rl.headroom import headroom, pass_at_k, table

    planner = TinyPlanner(TinyConfig(d_model=32, n_layers=1, n_heads=2, constrained=True, max_new_tokens=40))
    seeds = list(range(20260601, 20260617))
    res = headroom(planner, "ButtonUnmask", seeds, [1.5], samples=8, group_size=4)
    again = headroom(planner, "ButtonUnmask", seeds, [1.5], samples=8, group_size=4)
    assert again["temperatures"] == res["temperatures"]  # fixed sampling seeds
    (row,) = res["temperatures"]
    counts = row["per_seed_successes"]
    assert sum(counts) >= 1, "no sampled success: the identities below would hold vacuously"
    fail_c = [c for c, g in zip(counts, res["greedy"]) if not g]
    assert row["failing_seeds"] == len(fail_c) == len(res["failing"])
    assert row["failing_pass_at_k"]["1"] == pytest.approx(np.mean(fail_c) / 8)
    assert row["failing_pass_at_k"]["8"] == pytest.approx(np.mean([c > 0 for c in fail_c]))
    assert row["failing_ever_solved"] == pytest.approx(np.mean([c > 0 for c in fail_c]))
    assert row["failing_pass_at_k"]["2"] == pytest.approx(np.mean([pass_at_k(8, c, 2) for c in fail_c]))
    assert row["sampled_success"] == pytest.approx(sum(counts) / (8 * len(seeds)))
    assert "| 1.5 |" in table(res)


def test_bad_settings_are_one_line_errors():
    from robosteer.planners.base import make_planner
    from robosteer.rl.headroom import headroom

    with pytest.raises(RobosteerError, match="multiple of --group-size"):
        headroom(make_planner("oracle"), "ButtonUnmask", [1], [1.0], samples=6, group_size=4)
    with pytest.raises(RobosteerError, match="temperatures > 0"):
        headroom(make_planner("oracle"), "ButtonUnmask", [1], [0.0], samples=4, group_size=2)
