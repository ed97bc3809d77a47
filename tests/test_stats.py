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
