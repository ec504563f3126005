"""Tests of lira_jax.statistics: IQM, the robust seed statistic and eq:metric, with hand-computed numbers."""
import numpy as np
import pytest
from scipy import stats

from lira_jax import statistics as S


def test_iqm_known_values():
    # 8 values: trim 2 each side → mean of 3,4,5,6
    assert S.iqm([100, 1, 2, 3, 4, 5, 6, -50]) == pytest.approx(np.mean([2, 3, 4, 5]))
    x = np.arange(30.0)  # trim 7 each side → mean of 7..22
    assert S.iqm(x) == pytest.approx(14.5)
    np.testing.assert_allclose(S.iqm(np.stack([x, 2 * x])), [14.5, 29.0])
    with pytest.raises(ValueError):
        S.iqm([])


def test_robust_stat_drops_extremes_and_outliers():
    x = np.array([10.0, 11, 12, 13, 14, 15, 16, 17, 18, 100, -300, 19])
    r = S.robust_stat(x)
    # best (100) and worst (-300) first; the rest has no 1.5-IQR outlier
    kept = np.array([10.0, 11, 12, 13, 14, 15, 16, 17, 18, 19])
    np.testing.assert_allclose(np.sort(r.kept), kept)
    assert r.mean == pytest.approx(14.5)
    half = stats.t.ppf(0.975, 9) * np.std(kept, ddof=1) / np.sqrt(10)
    assert r.half_width == pytest.approx(half)
    # a second extreme value survives the best/worst cut but not the IQR rule
    y = np.array([10.0, 11, 12, 13, 14, 15, 16, 17, 18, 80, 100, 19])
    ry = S.robust_stat(y)
    assert 80.0 in ry.dropped and 100.0 in ry.dropped and 10.0 in ry.dropped
    assert ry.mean == pytest.approx(np.mean([11, 12, 13, 14, 15, 16, 17, 18, 19]))
    m, h = S.robust_mean_ci(x)
    assert (m, h) == (r.mean, r.half_width)
    with pytest.raises(ValueError):
        S.robust_stat([1.0, np.nan, 2.0])


def test_performance_metric_by_hand():
    scores = {
        "nominal": {"nominal": [10.0, 8.0], "k3": [5.0, 4.0], "k6": [0.0, 1.0]},
        "full": {"nominal": [6.0, 7.0], "k3": [6.0, 6.0], "k6": [5.0, 6.0]},
    }
    out = S.performance_metric(scores)
    # nominal: best_all = 10, best_m = 10
    np.testing.assert_allclose(out["nominal"], [(10 - 10) + (5 - 10) + (0 - 10), (8 - 10) + (4 - 10) + (1 - 10)])
    # full: best_m = 7
    np.testing.assert_allclose(out["full"], [(6 - 10) + (6 - 7) + (5 - 7), (7 - 10) + (6 - 7) + (6 - 7)])
    with pytest.raises(ValueError, match="nominal"):
        S.performance_metric({"x": {"k3": [1.0]}})
