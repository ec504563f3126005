"""Linear rational spline (LRS) flows, restricted (odd) splines and the RNF construction.

Everything here is an elementwise monotone map ``y = g(x)`` on scalars. Each function takes the
raw (unconstrained) spline parameters along a trailing axis and returns ``(y, logabsdet)`` with
``logabsdet = log|dy/dx|`` (or ``log|dx/dy|`` when ``inverse=True``) of the same shape as ``x``;
sum it over event axes yourself (the RNF helpers below do).

Four splines share one rational-linear core (Dolatabadi et al. 2020, spec/building-blocks.md §1.2-1.4):

====================== ====================== ============== ================ ===========
function               domain -> range        tails          derivatives      raw numbers
====================== ====================== ============== ================ ===========
``lrs``                [-B, B]^2              identity       K-1 (interior)   4K-1
``transformable_lrs``  [-B, B]^2              identity       K-1 (interior)   4K-1
``odd_lrs``            [0, B]^2 mirrored      identity       K (d_0..d_K-1)   4K
``box_lrs``            [-B, B] onto [-B, B]   none (clamp)   K+1 (all free)   4K+1
====================== ====================== ============== ================ ===========

- ``lrs`` uses exactly the LRS paper's reference parameterization (hmdolatabadi/LRS_NF, spec §1.1):
  softmax widths/heights with minimum 1e-3, ``1e-3 + softplus`` derivatives padded with the tail
  constant so ``d_0 = d_K = 1``, ``lambda = 0.95 sigmoid + 0.025``.
- The other three use the "transformability" parameterization of spec §2.3 ([PROPOSED]; the paper's
  "transformability 0.99", app:learn): alpha interpolates in parameter space between the identity
  (alpha = 0) and a free spline (alpha -> 1); all raw parameters 0 give exactly the identity.
- ``odd_lrs`` is the restricted spline of RNF (sec. "Restricted normalizing flows", spec §2.2):
  ``g(-x) = -g(x)``, so a symmetric base keeps its mean.
- ``box_lrs`` maps the disturbance box onto itself, for the adversary on a uniform base (eq:hrg).

Numerics (spec §1.6): every branch is evaluated on clamped arguments (``where``-clamps, whose
gradient is 1 inside and 0 outside, unlike ``clip``'s 1/2 at ties) and then selected with ``where``,
so the discarded branch is finite and ``jit``/``vmap``/``grad`` are finite everywhere, including at
knots, at +-B, in the tails and at ``theta == lambda``. The rational branches are written in the
algebraically equivalent "offset" forms ``y = y_k + ...``, ``y = y_{k+1} - ...`` (and likewise for
the inverse) whose numerators and denominators are sums of non-negative terms: no cancellation in
float32, and knots map exactly onto knots. Bins are picked with a one-hot sum (no gather).

Raw parameter layout (``split_params``): the LRS_NF coupling layer's order along the last axis,
``[widths K | heights K | lambdas K | derivatives rest]``.
"""
from __future__ import annotations

import math
import numbers
from typing import Callable, NamedTuple

import distrax
import jax
import jax.numpy as jnp

__all__ = [
    "DEFAULT_NUM_BINS",
    "DEFAULT_BOUND",
    "DEFAULT_ALPHA",
    "KINDS",
    "lrs",
    "odd_lrs",
    "box_lrs",
    "transformable_lrs",
    "num_params",
    "split_params",
    "spline",
    "spline_knots",
    "transform",
    "rnf_log_prob",
    "rnf_sample",
    "rnf_sample_and_log_prob",
    "box_flow_log_prob",
    "box_flow_sample",
    "box_flow_sample_and_log_prob",
    "LRSBijector",
    "OddLRSBijector",
    "BoxLRSBijector",
    "TransformableLRSBijector",
    "make_bijector",
    "rnf_distribution",
    "box_flow_distribution",
]

#: Bins per transformed scalar (LRS_NF's UCI runs use 8; the paper does not say).
DEFAULT_NUM_BINS = 8
#: Spline half-width in standardized coordinates (+-3 sigma; LRS_NF's UCI tail_bound).
DEFAULT_BOUND = 3.0
#: "Transformability" of app:learn.
DEFAULT_ALPHA = 0.99

KINDS = ("lrs", "odd", "box", "transformable")

_LOG2 = math.log(2.0)


# ---------------------------------------------------------------------------------------------
# validation helpers (only concrete Python numbers can be checked before tracing)


def _check_positive(name, value):
    if isinstance(value, numbers.Real) and not value > 0:
        raise ValueError(f"{name}: must be > 0, got {value!r}")


def _check_alpha(alpha):
    if isinstance(alpha, numbers.Real) and not 0.0 <= alpha < 1.0:
        raise ValueError(f"alpha: transformability must lie in [0, 1), got {alpha!r}")


def _check_shapes(fn, widths, heights, derivatives, lambdas, n_deriv_offset):
    k = widths.shape[-1]
    for name, arr, want in (("heights", heights, k), ("lambdas", lambdas, k),
                            ("derivatives", derivatives, k + n_deriv_offset)):
        if arr.shape[-1] != want:
            raise ValueError(
                f"{fn}: {name} must have {want} entries on the last axis for K = {k} bins "
                f"(widths.shape = {widths.shape}), got shape {arr.shape}")
    if k < 1:
        raise ValueError(f"{fn}: need at least one bin, got widths.shape = {widths.shape}")
    return k


def _wclamp(x, lo, hi):
    """``clip`` whose gradient is 1 on the closed interval (``jnp.clip`` gives 1/2 at the ends)."""
    return jnp.where(x < lo, lo, jnp.where(x > hi, hi, x))


def _st_clamp(t, lo, hi):
    """Clamp away float rounding overshoot (theta = 1 + ulp) but keep the exact gradient of t.

    For an overshoot of a few ulps ``hi - t`` is exact (Sterbenz) and ``t + (hi - t) == hi``.
    """
    return t + jax.lax.stop_gradient(jnp.clip(t, lo, hi) - t)


# ---------------------------------------------------------------------------------------------
# parameterization


def _knots(unnormalized, lo, hi, min_fraction):
    """Knot positions lo = k_0 < ... < k_K = hi from softmax fractions with a floor (spec §1.1).

    ``min_fraction + (1 - K min_fraction) softmax(u)``; with ``min_fraction = (1 - alpha)/K`` this is
    the transformability form ``(1-alpha)/K + alpha softmax(u)`` of spec §2.3. The end knots are set
    exactly (LRS_NF does the same) and bin sizes are recomputed as knot differences.
    """
    k = unnormalized.shape[-1]
    frac = min_fraction + (1.0 - min_fraction * k) * jax.nn.softmax(unnormalized, axis=-1)
    cum = lo + (hi - lo) * jnp.cumsum(frac, axis=-1)
    lead = jnp.full(cum.shape[:-1] + (1,), lo, cum.dtype)
    last = jnp.full(cum.shape[:-1] + (1,), hi, cum.dtype)
    return jnp.concatenate([lead, cum[..., :-1], last], axis=-1)


def _lrs_derivatives(unnormalized, min_derivative):
    # LRS_NF linear tails: pad with c = log(exp(1 - m) - 1) so that m + softplus(c) = 1 at both ends.
    c = math.log(math.expm1(1.0 - min_derivative))
    pad = jnp.full(unnormalized.shape[:-1] + (1,), c, unnormalized.dtype)
    u = jnp.concatenate([pad, unnormalized, pad], axis=-1)
    return min_derivative + jax.nn.softplus(u)


def _alpha_derivatives(unnormalized, alpha):
    # spec §2.3: u = 0 gives d = 1; alpha = 0.99 gives a minimum slope of 0.01.
    return (1.0 - alpha) + alpha * jax.nn.softplus(unnormalized) / _LOG2


def _alpha_lambdas(unnormalized, alpha):
    return (1.0 - alpha) / 2.0 + alpha * jax.nn.sigmoid(unnormalized)


class _Spline(NamedTuple):
    """Constrained spline: knots ``xk, yk`` [..., K+1], knot slopes ``d`` [..., K+1], ``lam`` [..., K]."""

    xk: jax.Array
    yk: jax.Array
    d: jax.Array
    lam: jax.Array


def _ones_col(a):
    return jnp.ones(a.shape[:-1] + (1,), a.dtype)


def _lrs_spline(widths, heights, derivatives, lambdas, bound, mw, mh, md):
    return _Spline(
        _knots(widths, -bound, bound, mw),
        _knots(heights, -bound, bound, mh),
        _lrs_derivatives(derivatives, md),
        0.95 * jax.nn.sigmoid(lambdas) + 0.025,
    )


def _transformable_spline(widths, heights, derivatives, lambdas, bound, alpha):
    k = widths.shape[-1]
    d = _alpha_derivatives(derivatives, alpha)
    one = _ones_col(d)
    return _Spline(
        _knots(widths, -bound, bound, (1.0 - alpha) / k),
        _knots(heights, -bound, bound, (1.0 - alpha) / k),
        jnp.concatenate([one, d, one], axis=-1),  # exact identity tails: d_0 = d_K = 1
        _alpha_lambdas(lambdas, alpha),
    )


def _odd_spline(widths, heights, derivatives, lambdas, bound, alpha):
    k = widths.shape[-1]
    d = _alpha_derivatives(derivatives, alpha)
    return _Spline(
        _knots(widths, 0.0, bound, (1.0 - alpha) / k),
        _knots(heights, 0.0, bound, (1.0 - alpha) / k),
        jnp.concatenate([d, _ones_col(d)], axis=-1),  # d_0 free (slope at 0 is even), d_K = 1
        _alpha_lambdas(lambdas, alpha),
    )


def _box_spline(widths, heights, derivatives, lambdas, bound, alpha):
    k = widths.shape[-1]
    return _Spline(
        _knots(widths, -bound, bound, (1.0 - alpha) / k),
        _knots(heights, -bound, bound, (1.0 - alpha) / k),
        _alpha_derivatives(derivatives, alpha),
        _alpha_lambdas(lambdas, alpha),
    )


# ---------------------------------------------------------------------------------------------
# rational-linear core (spec §1.2-1.4), inputs already inside [k_0, k_K]


def _bin_table(sp: _Spline):
    """Per-bin constants of spec §1.2, [..., 10, K], computed once on the parameters' own shape."""
    xa, xb = sp.xk[..., :-1], sp.xk[..., 1:]
    ya, yb = sp.yk[..., :-1], sp.yk[..., 1:]
    da, db = sp.d[..., :-1], sp.d[..., 1:]
    lam = sp.lam
    w, h = xb - xa, yb - ya
    wb = jnp.sqrt(da / db)  # wa = 1
    wc = (lam * da + (1.0 - lam) * wb * db) * (w / h)
    norm = (1.0 - lam) + lam * wb
    # yc - ya and yb - yc as positive multiples of h (no subtraction of nearby knots)
    dca = lam * wb * h / norm
    dbc = (1.0 - lam) * h / norm
    return jnp.stack([xa, xb, w, ya, yb, lam, wb, wc, dca, dbc], axis=-2)


def _select(table, knots, v):
    """Constants of the bin holding v: bin = number of interior knots <= v (already in [0, K-1]),
    picked with a one-hot sum (exact; elementwise, so cheap to compile, vmap and differentiate)."""
    k = table.shape[-1]
    idx = jnp.sum(v[..., None] >= knots[..., 1:-1], axis=-1)
    onehot = (idx[..., None] == jnp.arange(k)).astype(table.dtype)
    picked = jnp.sum(table * onehot[..., None, :], axis=-1)
    return tuple(picked[..., i] for i in range(table.shape[-2]))


def _core_forward(x, sp: _Spline):
    xa, xb, w, ya, yb, lam, wb, wc, dca, dbc = _select(_bin_table(sp), sp.xk, x)
    theta = (x - xa) / w
    left = theta <= lam
    # left piece in terms of t = theta (distance from x_k), exact y = y_k at theta = 0
    t1 = _st_clamp(jnp.where(left, theta, lam), 0.0, lam)
    den1 = (lam - t1) + wc * t1
    y1 = ya + wc * t1 * dca / den1
    ld1 = jnp.log(wc * lam * dca) - jnp.log(w) - 2.0 * jnp.log(den1)
    # right piece in terms of v = 1 - theta (distance to x_{k+1}), exact y = y_{k+1} at theta = 1
    v2 = _st_clamp(jnp.where(left, 1.0 - lam, (xb - x) / w), 0.0, 1.0 - lam)
    den2 = wc * v2 + wb * ((1.0 - lam) - v2)
    y2 = yb - wc * v2 * dbc / den2
    ld2 = jnp.log(wb * wc * (1.0 - lam) * dbc) - jnp.log(w) - 2.0 * jnp.log(den2)
    return _st_clamp(jnp.where(left, y1, y2), ya, yb), jnp.where(left, ld1, ld2)


def _core_inverse(y, sp: _Spline):
    xa, xb, w, ya, yb, lam, wb, wc, dca, dbc = _select(_bin_table(sp), sp.yk, y)
    y = _wclamp(y, ya, yb)
    # The piece is chosen on the same number that enters it (``y <= ya + dca`` can pass with y - ya a few ulps
    # above dca, then den1 < 0: a NaN log-det); both distances are clamped into their piece, so each
    # denominator stays positive.
    a = y - ya
    left = a <= dca
    # left piece: a = y - y_k in [0, yc - y_k]; x = x_k + theta w
    a1 = _st_clamp(jnp.where(left, a, dca), 0.0, dca)
    den1 = wc * (dca - a1) + a1
    x1 = xa + (lam * a1 / den1) * w
    ld1 = jnp.log(wc * lam * dca) + jnp.log(w) - 2.0 * jnp.log(den1)
    # right piece: b = y_{k+1} - y in [0, y_{k+1} - yc]; x = x_{k+1} - (1 - theta) w
    b2 = _st_clamp(jnp.where(left, dbc, yb - y), 0.0, dbc)
    den2 = wc * (dbc - b2) + wb * b2
    x2 = xb - (wb * (1.0 - lam) * b2 / den2) * w
    ld2 = jnp.log(wb * wc * (1.0 - lam) * dbc) + jnp.log(w) - 2.0 * jnp.log(den2)
    return _st_clamp(jnp.where(left, x1, x2), xa, xb), jnp.where(left, ld1, ld2)


def _prepare(x, widths, heights, derivatives, lambdas):
    """Common float dtype; x broadcast to the batch shape of x and the parameters' leading dims.
    The parameters keep their own shape: knots and bin constants are computed once per parameter
    set, not once per input."""
    x = jnp.asarray(x)
    dtype = jnp.result_type(x, widths, heights, derivatives, lambdas, float)
    arrs = [jnp.asarray(a, dtype) for a in (widths, heights, derivatives, lambdas)]
    batch = jnp.broadcast_shapes(x.shape, *(a.shape[:-1] for a in arrs))
    return jnp.broadcast_to(x.astype(dtype), batch), arrs


def _with_tails(x, sp: _Spline, bound, inverse):
    """Spline on [-B, B], identity (log-det 0) outside; evaluated on the clamped input (spec §1.6)."""
    inside = (x >= -bound) & (x <= bound)
    xc = _wclamp(x, -bound, bound)
    y, ld = (_core_inverse if inverse else _core_forward)(xc, sp)
    return jnp.where(inside, y, x), jnp.where(inside, ld, 0.0)


# ---------------------------------------------------------------------------------------------
# public splines


def lrs(x, widths, heights, derivatives, lambdas, *, bound, inverse=False,
        min_bin_width=1e-3, min_bin_height=1e-3, min_derivative=1e-3):
    """Linear rational spline with linear (identity) tails, LRS_NF's parameterization (spec §1).

    Args:
      x: inputs [...]. Outside [-bound, bound] the map is the identity with log-det 0.
      widths, heights, lambdas: unnormalized bin widths, heights, interior-point positions [..., K].
      derivatives: unnormalized interior knot slopes [..., K-1] (end slopes are 1, matching the tails).
        Parameter leading dims broadcast against ``x``.
      bound: B, the spline acts on [-B, B]^2.
      inverse: compute x = g^{-1}(y) (bin search on the y-knots) and log|dx/dy|.
      min_bin_width, min_bin_height, min_derivative: the reference's floors.
    Returns:
      ``(y, logabsdet)``, both of the broadcast shape of x; logabsdet elementwise.
    """
    _check_positive("bound", bound)
    k = _check_shapes("lrs", widths, heights, derivatives, lambdas, -1)
    for name, m in (("min_bin_width", min_bin_width), ("min_bin_height", min_bin_height)):
        if m * k > 1.0:
            raise ValueError(f"lrs: {name} * num_bins must be <= 1, got {m} * {k}")
    x, (w, h, d, lam) = _prepare(x, widths, heights, derivatives, lambdas)
    sp = _lrs_spline(w, h, d, lam, bound, min_bin_width, min_bin_height, min_derivative)
    return _with_tails(x, sp, bound, inverse)


def transformable_lrs(x, widths, heights, derivatives, lambdas, *, bound, alpha=DEFAULT_ALPHA,
                      inverse=False):
    """Ordinary (not odd) LRS with identity tails and the transformability parameterization (§2.3).

    The "standard CNF" of the paper's -RNF ablation. Shapes as ``lrs`` (derivatives [..., K-1]).
    Exactly the identity when all raw parameters are 0 or ``alpha == 0``.
    """
    _check_positive("bound", bound)
    _check_alpha(alpha)
    _check_shapes("transformable_lrs", widths, heights, derivatives, lambdas, -1)
    x, (w, h, d, lam) = _prepare(x, widths, heights, derivatives, lambdas)
    sp = _transformable_spline(w, h, d, lam, bound, alpha)
    return _with_tails(x, sp, bound, inverse)


def odd_lrs(x, widths, heights, derivatives, lambdas, *, bound, alpha=DEFAULT_ALPHA, inverse=False):
    """Odd (restricted) LRS of RNF, ``g(-x) = -g(x)`` (spec §2.2, parameterization §2.3).

    ``g(x) = sign(x) h(|x|)`` for |x| <= B with h a monotone LRS on [0, B]^2 (knots 0 = x_0 < ... <
    x_K = B), identity tails outside. widths, heights, derivatives (d_0..d_{K-1}; d_K = 1), lambdas:
    all [..., K] (4K numbers). Exactly the identity at raw 0 or ``alpha == 0``. The slope at 0 is
    d_0 from both sides, so g is C^1.
    """
    _check_positive("bound", bound)
    _check_alpha(alpha)
    _check_shapes("odd_lrs", widths, heights, derivatives, lambdas, 0)
    x, (w, h, d, lam) = _prepare(x, widths, heights, derivatives, lambdas)
    sp = _odd_spline(w, h, d, lam, bound, alpha)
    # sign as a constant (not jnp.abs/jnp.sign, whose derivative is 0 at x = 0) so that
    # d g / dx = h'(|x|) also at x = 0; s * (s * x) reproduces x exactly, so oddness is exact.
    s = jnp.where(x < 0, -1.0, 1.0).astype(x.dtype)
    a = s * x
    inside = a <= bound
    ac = jnp.where(inside, a, bound)
    y, ld = (_core_inverse if inverse else _core_forward)(ac, sp)
    return jnp.where(inside, s * y, x), jnp.where(inside, ld, 0.0)


def box_lrs(x, widths, heights, derivatives, lambdas, *, bound, alpha=DEFAULT_ALPHA, inverse=False):
    """LRS mapping the box [-B, B] onto itself, no tails (for the adversary on U(-B, B), eq:hrg).

    widths, heights, lambdas [..., K]; derivatives [..., K+1] (all knot slopes free, §2.3 form).
    Endpoints map to endpoints. Inputs outside the box are clamped to it first (so the output is
    always in the box and the log-det is the one at the nearest edge); the gradient w.r.t. such an
    input is 0. Exactly the identity at raw 0 or ``alpha == 0``.
    """
    _check_positive("bound", bound)
    _check_alpha(alpha)
    _check_shapes("box_lrs", widths, heights, derivatives, lambdas, 1)
    x, (w, h, d, lam) = _prepare(x, widths, heights, derivatives, lambdas)
    sp = _box_spline(w, h, d, lam, bound, alpha)
    return (_core_inverse if inverse else _core_forward)(_wclamp(x, -bound, bound), sp)


# ---------------------------------------------------------------------------------------------
# parameter bookkeeping

_DERIV_OFFSET = {"lrs": -1, "odd": 0, "box": 1, "transformable": -1}
_SPLINES: dict[str, Callable] = {"lrs": lrs, "odd": odd_lrs, "box": box_lrs,
                                 "transformable": transformable_lrs}


def _check_kind(kind):
    if kind not in _SPLINES:
        raise ValueError(f"kind: got {kind!r}; allowed: {list(KINDS)}")


def num_params(kind: str, num_bins: int) -> int:
    """Raw numbers per transformed scalar: lrs 4K-1, odd 4K, box 4K+1, transformable 4K-1."""
    _check_kind(kind)
    if not (isinstance(num_bins, numbers.Integral) and num_bins >= 1):
        raise ValueError(f"num_bins: must be an int >= 1, got {num_bins!r}")
    return 4 * num_bins + _DERIV_OFFSET[kind]


def split_params(raw, kind: str, num_bins: int):
    """Split the last axis ``[widths K | heights K | lambdas K | derivatives rest]`` (LRS_NF order).

    Returns ``(widths, heights, derivatives, lambdas)`` in the argument order of the spline functions.
    """
    p = num_params(kind, num_bins)
    raw = jnp.asarray(raw)
    if raw.shape[-1] != p:
        raise ValueError(f"split_params: kind {kind!r} with num_bins={num_bins} needs {p} numbers "
                         f"on the last axis, got shape {raw.shape}")
    k = num_bins
    return raw[..., :k], raw[..., k:2 * k], raw[..., 3 * k:], raw[..., 2 * k:3 * k]


def spline(kind: str) -> Callable:
    """The spline function of ``kind`` ("lrs", "odd", "box", "transformable")."""
    _check_kind(kind)
    return _SPLINES[kind]


def spline_knots(raw_params, *, kind: str, num_bins: int = DEFAULT_NUM_BINS, bound=DEFAULT_BOUND,
                 alpha=DEFAULT_ALPHA):
    """Constrained knots of the ``kind`` spline: ``(x_knots, y_knots, slopes)``, each [..., K+1].

    For "odd" these are the half-domain knots 0 = x_0 < ... < x_K = bound (mirror them for x < 0).
    For inspection, plotting and tests; the splines compute the same values internally.
    """
    w, h, d, lam = split_params(raw_params, kind, num_bins)
    if kind == "lrs":
        sp = _lrs_spline(w, h, d, lam, bound, 1e-3, 1e-3, 1e-3)
    else:
        sp = {"odd": _odd_spline, "box": _box_spline,
              "transformable": _transformable_spline}[kind](w, h, d, lam, bound, alpha)
    return sp.xk, sp.yk, sp.d


def transform(x, raw_params, *, kind: str, num_bins: int = DEFAULT_NUM_BINS,
              bound=DEFAULT_BOUND, alpha=DEFAULT_ALPHA, inverse=False):
    """Apply the ``kind`` spline with flat raw parameters ``raw_params`` [..., num_params].

    ``alpha`` is ignored for kind "lrs" (it has the reference's fixed floors instead).
    """
    parts = split_params(raw_params, kind, num_bins)
    if kind == "lrs":
        return lrs(x, *parts, bound=bound, inverse=inverse)
    return _SPLINES[kind](x, *parts, bound=bound, alpha=alpha, inverse=inverse)


# ---------------------------------------------------------------------------------------------
# RNF on a diagonal Gaussian (spec §2.4) and the box flow on a uniform base (eq:hrg)

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def _check_rnf_kind(kind):
    if kind not in ("odd", "transformable", "lrs"):
        raise ValueError(f"kind: an RNF on a Gaussian needs a spline with tails, one of "
                         f"['odd', 'transformable', 'lrs'], got {kind!r}")


def rnf_log_prob(y, loc, scale, raw_params, *, kind="odd", num_bins=DEFAULT_NUM_BINS,
                 bound=DEFAULT_BOUND, alpha=DEFAULT_ALPHA):
    """log p(y) of ``y = loc + scale * g(e)``, ``e ~ N(0, I)``, summed over the last (event) axis.

    The spline acts in the standardized coordinates ``u = (y - loc) / scale`` of the Gaussian, so
    with an odd spline (``kind="odd"``) E[y] = loc exactly (spec §2.4; paper sec. RNF). ``kind=
    "transformable"`` is the non-odd standard CNF of the -RNF ablation. y, loc, scale: [..., D]
    (broadcastable); raw_params: [..., D, num_params(kind, num_bins)].
    """
    _check_rnf_kind(kind)
    u = (y - loc) / scale
    e, ld = transform(u, raw_params, kind=kind, num_bins=num_bins, bound=bound, alpha=alpha,
                      inverse=True)
    lp = -0.5 * jnp.square(e) - _HALF_LOG_2PI - jnp.log(scale) + ld
    return jnp.sum(lp, axis=-1)


def _rnf_shape(loc, scale, raw_params):
    return jnp.broadcast_shapes(jnp.shape(loc), jnp.shape(scale), jnp.shape(raw_params)[:-1])


def rnf_sample_and_log_prob(key, loc, scale, raw_params, *, kind="odd", num_bins=DEFAULT_NUM_BINS,
                            bound=DEFAULT_BOUND, alpha=DEFAULT_ALPHA):
    """Reparameterized sample of the RNF (see ``rnf_log_prob``) and its log-density (forward log-dets)."""
    _check_rnf_kind(kind)
    shape = _rnf_shape(loc, scale, raw_params)
    e = jax.random.normal(key, shape, jnp.result_type(loc, scale, raw_params, float))
    u, ld = transform(e, raw_params, kind=kind, num_bins=num_bins, bound=bound, alpha=alpha)
    y = loc + scale * u
    lp = -0.5 * jnp.square(e) - _HALF_LOG_2PI - jnp.log(scale) - ld
    return y, jnp.sum(lp, axis=-1)


def rnf_sample(key, loc, scale, raw_params, *, kind="odd", num_bins=DEFAULT_NUM_BINS,
               bound=DEFAULT_BOUND, alpha=DEFAULT_ALPHA):
    """Reparameterized sample ``y = loc + scale * g(e)``, ``e ~ N(0, I)`` of shape [..., D]."""
    return rnf_sample_and_log_prob(key, loc, scale, raw_params, kind=kind, num_bins=num_bins,
                                   bound=bound, alpha=alpha)[0]


def box_flow_log_prob(d, raw_params, *, d_max, num_bins=DEFAULT_NUM_BINS, alpha=DEFAULT_ALPHA):
    """log density of ``d = g(x)``, ``x ~ U(-d_max, d_max)`` per dim, g = ``box_lrs``; summed over the
    last axis. raw_params: [..., D, 4K+1]. Values outside the box are treated as at the nearest edge."""
    x, ld = transform(d, raw_params, kind="box", num_bins=num_bins, bound=d_max, alpha=alpha,
                      inverse=True)
    return jnp.sum(ld - jnp.log(2.0 * d_max) * jnp.ones_like(x), axis=-1)


def box_flow_sample_and_log_prob(key, raw_params, *, d_max, num_bins=DEFAULT_NUM_BINS,
                                 alpha=DEFAULT_ALPHA):
    """Sample of the box flow (a base draw from U(-d_max, d_max) pushed through ``box_lrs``) and its
    log-density."""
    shape = jnp.shape(raw_params)[:-1]
    x = jax.random.uniform(key, shape, jnp.result_type(raw_params, float), -d_max, d_max)
    d, ld = transform(x, raw_params, kind="box", num_bins=num_bins, bound=d_max, alpha=alpha)
    return d, jnp.sum(-ld - jnp.log(2.0 * d_max) * jnp.ones_like(x), axis=-1)


def box_flow_sample(key, raw_params, *, d_max, num_bins=DEFAULT_NUM_BINS, alpha=DEFAULT_ALPHA):
    """Sample of the box flow, shape ``raw_params.shape[:-1]``."""
    return box_flow_sample_and_log_prob(key, raw_params, d_max=d_max, num_bins=num_bins,
                                        alpha=alpha)[0]


# ---------------------------------------------------------------------------------------------
# distrax wrappers


class _SplineBijector(distrax.Bijector):
    _kind = None

    def __init__(self, widths, heights, derivatives, lambdas, *, bound, **kwargs):
        super().__init__(event_ndims_in=0)
        self.widths, self.heights = widths, heights
        self.derivatives, self.lambdas = derivatives, lambdas
        self.bound = bound
        self._kwargs = kwargs
        # validate eagerly, before any trace
        _check_shapes(type(self).__name__, jnp.asarray(widths), jnp.asarray(heights),
                      jnp.asarray(derivatives), jnp.asarray(lambdas), _DERIV_OFFSET[self._kind])

    @classmethod
    def from_raw(cls, raw_params, *, num_bins=DEFAULT_NUM_BINS, bound=DEFAULT_BOUND, **kwargs):
        """Build from a flat raw vector [..., num_params(kind, num_bins)] (``split_params`` layout)."""
        return cls(*split_params(raw_params, cls._kind, num_bins), bound=bound, **kwargs)

    def _call(self, x, inverse):
        return _SPLINES[self._kind](x, self.widths, self.heights, self.derivatives, self.lambdas,
                                    bound=self.bound, inverse=inverse, **self._kwargs)

    def forward_and_log_det(self, x):
        return self._call(x, False)

    def inverse_and_log_det(self, y):
        return self._call(y, True)

    def same_as(self, other):
        return type(self) is type(other) and all(
            getattr(self, n) is getattr(other, n)
            for n in ("widths", "heights", "derivatives", "lambdas", "bound"))


class LRSBijector(_SplineBijector):
    """distrax bijector of ``lrs`` (event_ndims_in = 0; parameters as ``lrs``)."""

    _kind = "lrs"

    def __init__(self, widths, heights, derivatives, lambdas, *, bound=DEFAULT_BOUND,
                 min_bin_width=1e-3, min_bin_height=1e-3, min_derivative=1e-3):
        super().__init__(widths, heights, derivatives, lambdas, bound=bound,
                         min_bin_width=min_bin_width, min_bin_height=min_bin_height,
                         min_derivative=min_derivative)


class _AlphaBijector(_SplineBijector):
    def __init__(self, widths, heights, derivatives, lambdas, *, bound=DEFAULT_BOUND,
                 alpha=DEFAULT_ALPHA):
        super().__init__(widths, heights, derivatives, lambdas, bound=bound, alpha=alpha)


class OddLRSBijector(_AlphaBijector):
    """distrax bijector of ``odd_lrs`` (event_ndims_in = 0)."""

    _kind = "odd"


class BoxLRSBijector(_AlphaBijector):
    """distrax bijector of ``box_lrs`` (event_ndims_in = 0): [-bound, bound] onto itself."""

    _kind = "box"


class TransformableLRSBijector(_AlphaBijector):
    """distrax bijector of ``transformable_lrs`` (event_ndims_in = 0)."""

    _kind = "transformable"


_BIJECTORS = {"lrs": LRSBijector, "odd": OddLRSBijector, "box": BoxLRSBijector,
              "transformable": TransformableLRSBijector}


def make_bijector(kind, raw_params, *, num_bins=DEFAULT_NUM_BINS, bound=DEFAULT_BOUND,
                  alpha=DEFAULT_ALPHA) -> distrax.Bijector:
    """The distrax bijector of ``kind`` from flat raw parameters (alpha unused for "lrs")."""
    _check_kind(kind)
    extra = {} if kind == "lrs" else {"alpha": alpha}
    return _BIJECTORS[kind].from_raw(raw_params, num_bins=num_bins, bound=bound, **extra)


def rnf_distribution(loc, scale, raw_params, *, kind="odd", num_bins=DEFAULT_NUM_BINS,
                     bound=DEFAULT_BOUND, alpha=DEFAULT_ALPHA) -> distrax.Distribution:
    """distrax form of the RNF: N(0, 1) -> spline -> ``loc + scale * u``, Independent over the last axis.

    Same numbers as ``rnf_log_prob`` / ``rnf_sample`` (event shape [D]).
    """
    _check_rnf_kind(kind)
    shape = _rnf_shape(loc, scale, raw_params)
    dtype = jnp.result_type(loc, scale, raw_params, float)
    base = distrax.Normal(jnp.zeros(shape, dtype), jnp.ones(shape, dtype))
    affine = distrax.ScalarAffine(shift=jnp.broadcast_to(loc, shape),
                                  scale=jnp.broadcast_to(scale, shape))
    flow = distrax.Chain([affine, make_bijector(kind, raw_params, num_bins=num_bins, bound=bound,
                                                alpha=alpha)])
    return distrax.Independent(distrax.Transformed(base, flow), reinterpreted_batch_ndims=1)


def box_flow_distribution(raw_params, *, d_max, num_bins=DEFAULT_NUM_BINS,
                          alpha=DEFAULT_ALPHA) -> distrax.Distribution:
    """distrax form of the adversary's flow (eq:hrg): U(-d_max, d_max) -> ``box_lrs``, Independent over
    the last axis. Same numbers as ``box_flow_log_prob`` / ``box_flow_sample``."""
    shape = jnp.shape(raw_params)[:-1]
    dtype = jnp.result_type(raw_params, float)
    base = distrax.Uniform(jnp.full(shape, -d_max, dtype), jnp.full(shape, d_max, dtype))
    flow = make_bijector("box", raw_params, num_bins=num_bins, bound=d_max, alpha=alpha)
    return distrax.Independent(distrax.Transformed(base, flow), reinterpreted_batch_ndims=1)
