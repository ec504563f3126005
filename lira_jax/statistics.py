"""Statistics of the paper's evaluation protocol (section "Numerical verification", Table "performance").

- Per model: the interquartile mean (IQM) of the returns of its 30 test trials (Agarwal et al. 2021).
- Per condition: a noise-robust statistic of the 12 models: "the best and worst cases are excluded at
  first, the outliers detected by the 1.5 IQR rule are also excluded, the remaining results are
  averaged with 95 % confidence interval" (Student-t interval of the mean).
- eq:metric: (S^nominal − max_{methods, models} S^nominal) + Σ_{i ∈ noises} (S^i − max_{models} S^nominal),
  with S the per-model IQM return; the inner max of the second term runs over the models of the same
  method.

Host-side numpy/scipy (these run once per evaluation, on small arrays).
"""
from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np
from scipy import stats


def iqm(x, axis=-1):
    """Interquartile mean: the mean of the middle 50 % (``scipy.stats.trim_mean(x, 0.25)``)."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[axis] == 0:
        raise ValueError("iqm: empty input")
    return stats.trim_mean(x, 0.25, axis=axis)


class RobustStat(NamedTuple):
    mean: float
    half_width: float  # of the 95 % confidence interval
    kept: np.ndarray  # the values that entered the mean
    dropped: np.ndarray  # best/worst and 1.5-IQR outliers


def robust_stat(x, confidence: float = 0.95) -> RobustStat:
    """The paper's seed statistic: drop best and worst, drop 1.5-IQR outliers, mean ± t-interval.

    With fewer than 3 values nothing is dropped (there is no best/worst to exclude meaningfully);
    with a single remaining value the half width is NaN.
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    if x.size == 0:
        raise ValueError("robust_stat: empty input")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"robust_stat: non-finite values in {x}")
    order = np.argsort(x, kind="stable")
    if x.size >= 3:
        core_idx = order[1:-1]
    else:
        core_idx = order
    core = x[core_idx]
    q1, q3 = np.percentile(core, [25, 75])
    iqr = q3 - q1
    inlier = (core >= q1 - 1.5 * iqr) & (core <= q3 + 1.5 * iqr)
    kept = core[inlier]
    dropped_mask = np.ones(x.size, bool)
    dropped_mask[core_idx[inlier]] = False
    n = kept.size
    mean = float(np.mean(kept))
    if n > 1:
        sem = float(np.std(kept, ddof=1) / np.sqrt(n))
        half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * sem)
    else:
        half = float("nan")
    return RobustStat(mean, half, kept, x[dropped_mask])


def robust_mean_ci(x, confidence: float = 0.95):
    """(mean, half width of the 95 % CI) of :func:`robust_stat` (DESIGN.md §5 name)."""
    r = robust_stat(x, confidence)
    return r.mean, r.half_width


def performance_metric(scores: Mapping[str, Mapping[str, Sequence[float]]],
                       nominal: str = "nominal") -> dict[str, np.ndarray]:
    """eq:metric per model. ``scores[method][disturbance]`` = per-model IQM returns ([models]).

    Returns ``{method: [models]}`` of (S^nom − max over all methods and models of S^nom)
    + Σ_{noises} (S^noise − max over this method's models of S^nom).
    """
    if not scores:
        raise ValueError("performance_metric: no methods")
    for m, by_dist in scores.items():
        if nominal not in by_dist:
            raise ValueError(f"performance_metric: method {m!r} has no {nominal!r} scores "
                             f"(has {sorted(by_dist)})")
    best_all = max(float(np.max(np.asarray(v[nominal]))) for v in scores.values())
    out = {}
    for m, by_dist in scores.items():
        s_nom = np.asarray(by_dist[nominal], dtype=np.float64)
        best_m = float(np.max(s_nom))
        value = s_nom - best_all
        for dist, s in by_dist.items():
            if dist == nominal:
                continue
            s = np.asarray(s, dtype=np.float64)
            if s.shape != s_nom.shape:
                raise ValueError(f"performance_metric: {m!r}/{dist!r} has {s.shape} models, "
                                 f"{nominal!r} has {s_nom.shape}")
            value = value + (s - best_m)
        out[m] = value
    return out
