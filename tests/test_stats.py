import pytest

from robosteer.eval.stats import mean_std, wilson


def test_wilson_hand_computed():
    # p = 0.8, n = 10, z = 1.96: centre 0.71675, half-width 0.22657
    lo, hi = wilson(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)


def test_wilson_edges():
    assert wilson(0, 0) == (0.0, 1.0)
    lo, hi = wilson(0, 50)
    assert lo == 0.0 and hi == pytest.approx(0.0714, abs=1e-4)
    lo, hi = wilson(50, 50)
    assert hi == 1.0 and lo == pytest.approx(0.9286, abs=1e-4)
    with pytest.raises(ValueError):
        wilson(3, 2)


def test_mean_std_sample():
    m, s = mean_std([0.30, 0.28, 0.32])
    assert m == pytest.approx(0.30) and s == pytest.approx(0.02)
    assert mean_std([0.5]) == (0.5, 0.0)


def test_exact_mcnemar_on_hand_computed_tails():
    from robosteer.eval.stats import mcnemar_exact

    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32)  # 2 * P(X <= 0), X ~ Bin(5, 1/2)
    assert mcnemar_exact(4, 1) == pytest.approx(2 * 6 / 32)  # 2 * (C(5,0) + C(5,1)) / 2^5
    assert mcnemar_exact(3, 3) == 1.0 and mcnemar_exact(0, 0) == 1.0  # capped; no discordant pairs
    assert mcnemar_exact(134, 89) == pytest.approx(0.00313, abs=5e-5)  # the study's GRPO vs SFT counts
    assert mcnemar_exact(600, 400) == pytest.approx(2.7285e-10, rel=1e-4)  # scipy binomtest; 0.5^1000 nears underflow
    assert 0.0 <= mcnemar_exact(0, 2000) < 1e-300  # a number, not nan or an overflow
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 3)


def test_paired_counts_match_on_common_seeds_only():
    from robosteer.eval.stats import paired

    a = {"1": True, "2": True, "3": False, "4": False, "9": True}
    b = {"1": True, "2": False, "3": True, "4": False, "5": True}
    r = paired(a, b)  # seeds 9 and 5 were run by one planner only
    assert (r["n"], r["both"], r["only_a"], r["only_b"], r["neither"]) == (4, 1, 1, 1, 1)
    assert r["difference"] == 0.0 and r["p_mcnemar"] == 1.0
