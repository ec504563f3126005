"""AccelMPPI: sampling-based MPC with reverse-KL weights, pseudo-rejection and adaptive acceleration.

LiRA plans with AccelMPPI (paper appendix ``app:mpc``; Kobayashi & Fukumoto, arXiv 2212.04298). The cited
paper's full text was not available; this module implements ``shared/spec/accelmppi.md`` ("spec" below),
which reconstructs it from the only public port (K. Honda's C++ ``ReverseMPPI``) plus a derivation.
What is verified and what is reconstructed is listed per function and in ``docs/mpc.md``.

One control step (spec §2), for the diagonal-Gaussian policy over the ``[H, m]`` action sequence:

* draw ``num_candidates`` sequences from the sampling policy, clip them to the action box (§3.1);
* keep ``keep_ratio`` of them by pseudo-rejection against the negative policy π⁻, **before** any model
  call (§3.2);
* roll the kept ones out with ``returns_fn`` and turn the returns into split positive/negative weights
  (§3.3);
* one mirror-descent step on mean **and** scale for π⁺ (§3.4) and for π⁻ (§3.5);
* AGD+-style acceleration of π⁺ with the noise-adaptive slowdown gain ζ (§3.6, a reconstruction, behind
  ``accelerate``);
* after ``iterations`` iterations: warm start of the next prior, with an optional one-step time shift (§3.7).

The factory follows optax: :func:`accel_mppi` returns a :class:`Planner` NamedTuple of pure functions whose
state is a pytree, so ``jax.jit(jax.vmap(planner.solve))`` plans for many agents at once. A plain MPPI
baseline with the same sample budget is the same planner with :func:`mppi_config`.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.scipy.stats import norm

from lira_jax import checks

Array = jax.Array
ReturnsFn = Callable[[Array], Array]  # [N, H, m] -> [N]

_WEIGHTINGS = ("reverse", "softmax")
_REJECTION_RULES = ("honda", "responsibility")
_SELECTIONS = ("gumbel", "top", "replacement")


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AccelMPPIConfig:
    """Hyperparameters of AccelMPPI; defaults are LiRA's values (paper appendix ``app:mpc``, spec §4).

    All fields are static: they fix the structure and the sizes of the compiled program.

    Attributes:
      horizon: H, steps of the planned action sequence (paper: "up to 12 time steps ahead").
      num_candidates: N_c, candidates drawn per iteration (1024 in simulation, 256 on the robot).
      keep_ratio: fraction of the candidates kept by pseudo-rejection and rolled out (paper: 1/4, spec §3.2).
        ``num_candidates * keep_ratio`` must be a positive integer N. Without rejection only N candidates
        are drawn, so every variant uses the same number of model rollouts per iteration.
      iterations: K, the maximum (and default) number of iterations per control step (paper: 4).
      step_size: η of the mirror-descent step (paper: 0.25, spec §3.4); in (0, 1].
      inverse_temperature: β of the weights (paper: 1, spec §3.3).
      negative_ratio: κ, ratio of the negative weights (paper: "update ratio ... negative results" = 1).
      slowdown_gain: ζ of the adaptive acceleration (paper: 0.5; spec §3.6), in [0, 1].
      accelerate: use the adaptive acceleration of spec §3.6 (a reconstruction: see docs/deviations.md).
      rejection: pseudo-rejection of candidates before evaluation (spec §3.2). Needs ``weighting="reverse"``.
      warm_start_ratio: η_ws of the warm start toward the last solution (paper: = step size 0.25, §3.7).
      time_shift: shift the solution one step before the warm start (spec §3.7 recommendation; a deviation).
      action_low, action_high: the action box (normalised actions).
      sigma_min: floor on every σ (spec §3.1 [I]): 0.05, 2.5 % of the [-1, 1] box; see docs/deviations.md.
      init_mean, init_scale: the first prior N(init_mean, init_scale²) of π⁺ and π⁻ (paper: standard normal).
      weighting: ``"reverse"`` (AccelMPPI, spec §3.3) or ``"softmax"`` (plain MPPI: w = softmax(βR), no
        negative policy). See :func:`mppi_config`.
      rejection_rule: ``"honda"`` (spec §3.2, Honda's rule with the density fixed) or ``"responsibility"``
        (the mixture-responsibility alternative of spec §3.2).
      selection: how N of the N_c candidates are kept: ``"gumbel"`` (proportional to g, without replacement,
        by Gumbel-top-k), ``"top"`` (deterministic top-N of g), ``"replacement"`` (Honda: with replacement).
      normalize_returns: standardise the returns of each iteration before weighting (off in the paper;
        for reward scales where β = 1 makes the weights one-hot, spec §4).
      unroll: compile ``solve`` with the full budget of K iterations (and the agent's H-step model
        rollout) as straight-line code instead of XLA loops. The same arithmetic; on a GPU, where one
        control step is bound by kernel-launch latency, fewer launches and loop round trips. Longer compiles.
    """

    horizon: int = 12
    num_candidates: int = 1024
    keep_ratio: float = 0.25
    iterations: int = 4
    step_size: float = 0.25
    inverse_temperature: float = 1.0
    negative_ratio: float = 1.0
    slowdown_gain: float = 0.5
    accelerate: bool = True
    rejection: bool = True
    warm_start_ratio: float = 0.25
    time_shift: bool = True
    action_low: float = -1.0
    action_high: float = 1.0
    sigma_min: float = 0.05
    init_mean: float = 0.0
    init_scale: float = 1.0
    weighting: str = "reverse"
    rejection_rule: str = "honda"
    selection: str = "gumbel"
    normalize_returns: bool = False
    unroll: bool = False

    def __post_init__(self):
        need = checks.fields(self)

        def fail(name, allowed):
            need(False, name, allowed)

        for name in ("horizon", "num_candidates", "iterations"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                fail(name, "an integer >= 1")
        for name in ("accelerate", "rejection", "time_shift", "normalize_returns", "unroll"):
            if not isinstance(getattr(self, name), bool):
                fail(name, "True or False")
        floats = ("keep_ratio", "step_size", "inverse_temperature", "negative_ratio", "slowdown_gain",
                  "warm_start_ratio", "action_low", "action_high", "sigma_min", "init_mean", "init_scale")
        for name in floats:
            v = getattr(self, name)
            if (not isinstance(v, (int, float)) or isinstance(v, bool)
                    or not math.isfinite(float(v))):
                fail(name, "a finite real number")
        if not 0.0 < self.keep_ratio <= 1.0:
            fail("keep_ratio", "0 < keep_ratio <= 1")
        kept = self.num_candidates * self.keep_ratio
        if abs(kept - round(kept)) > 1e-9 or round(kept) < 1:
            raise ValueError(
                f"AccelMPPIConfig: num_candidates * keep_ratio = {self.num_candidates} * {self.keep_ratio}"
                f" = {kept} must be a positive integer (the number of candidates rolled out)")
        if not 0.0 < self.step_size <= 1.0:
            fail("step_size", "0 < step_size <= 1 (larger steps leave the action box)")
        if not self.inverse_temperature > 0.0:
            fail("inverse_temperature", "> 0")
        if not self.negative_ratio >= 0.0:
            fail("negative_ratio", ">= 0")
        if not 0.0 <= self.slowdown_gain <= 1.0:
            fail("slowdown_gain", "0 <= slowdown_gain <= 1")
        if not 0.0 <= self.warm_start_ratio <= 1.0:
            fail("warm_start_ratio", "0 <= warm_start_ratio <= 1")
        if not self.action_low < self.action_high:
            raise ValueError(f"AccelMPPIConfig: action_low={self.action_low!r} must be < "
                             f"action_high={self.action_high!r}")
        if not self.sigma_min > 0.0:
            fail("sigma_min", "> 0 (log-densities need sigma > 0)")
        if not self.init_scale >= self.sigma_min:
            fail("init_scale", f">= sigma_min={self.sigma_min}")
        if not self.action_low <= self.init_mean <= self.action_high:
            fail("init_mean", f"a value in [action_low, action_high] = [{self.action_low}, {self.action_high}]")
        if self.weighting not in _WEIGHTINGS:
            fail("weighting", _WEIGHTINGS)
        if self.rejection_rule not in _REJECTION_RULES:
            fail("rejection_rule", _REJECTION_RULES)
        if self.selection not in _SELECTIONS:
            fail("selection", _SELECTIONS)
        if self.rejection and self.weighting != "reverse":
            raise ValueError(
                "AccelMPPIConfig: rejection=True needs weighting='reverse' (the negative policy that the"
                f" rejection scores against is fitted only by the reverse weights); got weighting="
                f"{self.weighting!r}. Use mppi_config() for plain MPPI.")

    @property
    def num_kept(self) -> int:
        """N, the number of candidates rolled out per iteration."""
        return int(round(self.num_candidates * self.keep_ratio))

    @property
    def num_drawn(self) -> int:
        """Candidates drawn per iteration: N_c with rejection, N without (same rollout budget)."""
        return self.num_candidates if self.rejection else self.num_kept


def mppi_config(**overrides) -> AccelMPPIConfig:
    """Plain MPPI at the same sample budget: softmax(βR) weights, no negative policy, no rejection, no
    acceleration; it draws and rolls out N = num_candidates * keep_ratio candidates per iteration, with the
    same mirror-descent step on mean and scale, warm start, time shift, bounds and σ floor.

    ``overrides`` replace any field (e.g. ``num_candidates=256``)."""
    fields = dict(weighting="softmax", rejection=False, accelerate=False)
    fields.update(overrides)
    return AccelMPPIConfig(**fields)


def parse_overrides(items, base: Optional[AccelMPPIConfig] = None, option: str = "--planner") -> dict:
    """``["warm_start_ratio=1.0", ...]`` → ``{"warm_start_ratio": 1.0}``: each value converted to its field's type
    (bool: true/false; int; float; str), then checked by :class:`AccelMPPIConfig` itself as a replacement of the
    fields of ``base`` (default: the defaults). A bad item raises ``ValueError`` naming ``option``, the item and what
    is allowed (the command-line tools turn it into exit code 2 before anything compiles)."""
    base = AccelMPPIConfig() if base is None else base
    fields = {f.name for f in dataclasses.fields(AccelMPPIConfig)}
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        name, text = name.strip(), text.strip()
        if not sep or name not in fields:
            raise ValueError(f"{option} {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(fields))}")
        kind = type(getattr(base, name))
        try:
            out[name] = {"true": True, "false": False}[text.lower()] if kind is bool else kind(text)
        except (KeyError, ValueError):
            raise ValueError(f"{option} {item!r}: {name} takes a {kind.__name__}"
                             + (" (true or false)" if kind is bool else "")) from None
    try:
        dataclasses.replace(base, **out)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{option} {' '.join(items)}: {e}") from None
    return out


# --------------------------------------------------------------------------------------------------
# State, carry, info
# --------------------------------------------------------------------------------------------------


class PlannerState(NamedTuple):
    """Warm-start priors θ⁺₀ = (mean, scale) and θ⁻₀ = (negative_mean, negative_scale), each [H, m] (§3.7)."""
    mean: Array
    scale: Array
    negative_mean: Array
    negative_scale: Array


class SolveCarry(NamedTuple):
    """Iteration state of one control step (step-wise API).

    ``y`` is the output sequence of π⁺ and ``v`` the aggressive AGD+ sequence, both in φ = (mean, log σ)
    coordinates (spec §3.6); without acceleration ``y`` is π⁺ itself and ``v`` is unused.
    """
    k: Array                # iterations done (int32)
    key: Array              # base key of this control step; iteration k uses fold_in(key, k)
    y_mean: Array
    y_log_scale: Array
    v_mean: Array
    v_log_scale: Array
    accel_sum: Array        # A
    accel_weight: Array     # α
    negative_mean: Array
    negative_scale: Array
    best_return: Array
    mean_return: Array
    best_actions: Array     # [H, m], best kept candidate of the last iteration
    noise_ratio: Array      # ν of the last iteration (spec §3.6)


class SolveInfo(NamedTuple):
    """Diagnostics of one control step.

    Attributes:
      scale: σ of the optimised plan, [H, m]; the agent's exploration noise uses it (paper ``app:mpc``).
      iterations: iterations that ran (int32).
      best_return, mean_return: max and mean return of the candidates rolled out in the last iteration
        (−inf when no iteration ran).
      best_actions: best candidate of the last iteration, [H, m].
      negative_mean, negative_scale: the optimised negative policy π⁻, [H, m].
      noise_ratio: ν of the last iteration, the estimated noise share of the update (spec §3.6).
    """
    scale: Array
    iterations: Array
    best_return: Array
    mean_return: Array
    best_actions: Array
    negative_mean: Array
    negative_scale: Array
    noise_ratio: Array


class Planner(NamedTuple):
    """Pure functions of one planner (optax-style factory product); see :func:`accel_mppi`."""
    init: Callable[[], PlannerState]
    solve: Callable[..., tuple]
    begin: Callable[[PlannerState, Array], SolveCarry]
    iterate: Callable[[SolveCarry, ReturnsFn], SolveCarry]
    finish: Callable[[SolveCarry, PlannerState], tuple]
    config: AccelMPPIConfig
    action_dim: int


# --------------------------------------------------------------------------------------------------
# Update laws (spec §3), as standalone pure functions
# --------------------------------------------------------------------------------------------------


def split_weights(returns: Array, inverse_temperature: float = 1.0, negative_ratio: float = 1.0):
    """Reverse-KL weights split into positive and negative sets (spec §3.3, Honda's ``calc_weights``).

    ``r = softmax(βR) − κ softmax(−βR)``; ``w⁺ ∝ max(r, 0)`` and ``w⁻ ∝ max(−r, 0)``, each renormalised.

    Returns:
      ``(w_pos, w_neg, valid_pos, valid_neg)``. A set whose unnormalised sum is zero (e.g. all returns
      equal, where Honda's code divides by zero) is returned as zeros with ``valid = False``, and the
      corresponding update is skipped (guard, spec §3.3 [I]).
    """
    p = jax.nn.softmax(inverse_temperature * returns)
    n = jax.nn.softmax(-inverse_temperature * returns)   # softmax subtracts the max of −βR: no overflow
    r = p - negative_ratio * n

    def normalise(u):
        total = jnp.sum(u)
        valid = total > 1e-20
        return jnp.where(valid, u / jnp.where(valid, total, 1.0), 0.0), valid

    w_pos, valid_pos = normalise(jnp.maximum(r, 0.0))
    w_neg, valid_neg = normalise(jnp.maximum(-r, 0.0))
    return w_pos, w_neg, valid_pos, valid_neg


def md_step(mean: Array, scale: Array, samples: Array, weights: Array, step_size: float):
    """One mirror-descent step of a diagonal Gaussian on mean **and** scale (spec §3.4).

    With the reference (μ, σ), samples a_i and weights w_i (Σ w = 1):
    ``μ̂ = Σ w a``, ``ρ = Σ w (a − μ)² / σ²``, ``μ' = μ + η(μ̂ − μ)``,
    ``σ' = ½(τ + sqrt(τ² + 4σ²))`` with ``τ = −ησ(1 − ρ)``: the exact minimiser of the linearised weighted
    NLL plus KL(π' ‖ π) [σ term derived in the spec, I; the quadratic-root form is Honda's, V].
    σ' is computed in the cancellation-free form for either sign of τ, so σ' > 0 always.

    Returns ``(mean', scale', mean_hat)`` with shapes [H, m].
    """
    w = weights[:, None, None]
    mean_hat = jnp.sum(w * samples, axis=0)
    rho = jnp.sum(w * jnp.square(samples - mean), axis=0) / jnp.square(scale)
    new_mean = mean + step_size * (mean_hat - mean)
    tau = -step_size * scale * (1.0 - rho)
    root = jnp.sqrt(jnp.square(tau) + 4.0 * jnp.square(scale))
    # τ ≥ 0: ½(τ + root); τ < 0: 2σ²/(root − τ) avoids cancelling root against |τ|.
    new_scale = jnp.where(tau >= 0.0, 0.5 * (tau + root),
                          2.0 * jnp.square(scale) / (root - jnp.minimum(tau, 0.0)))
    return new_mean, new_scale, mean_hat


def rejection_log_scores(samples: Array, mean: Array, scale: Array, negative_mean: Array,
                         negative_scale: Array, rule: str = "honda") -> Array:
    """Log selection score ``log g_j`` of each candidate; no model call (spec §3.2).

    ``rule="honda"``: Honda's rule with the density fixed,
    ``log g = −Σ_e logaddexp(log π_x,e(μ⁻_e), log π⁻_e(ã_e))``: candidates likely under π⁻ are down-weighted.
    ``rule="responsibility"``: ``log g = −Σ_e softplus(log π⁻_e(ã) − log π_x,e(ã))``.

    Args: samples [N_c, H, m]; the sampling policy (mean, scale) and π⁻ (negative_mean, negative_scale),
    each [H, m]. Returns [N_c].
    """
    log_neg = norm.logpdf(samples, negative_mean, negative_scale)
    if rule == "honda":
        log_const = norm.logpdf(negative_mean, mean, scale)        # density of μ⁻ under π_x
        per_elem = -jnp.logaddexp(log_const, log_neg)
    elif rule == "responsibility":
        per_elem = -jax.nn.softplus(log_neg - norm.logpdf(samples, mean, scale))
    else:
        raise ValueError(f"rule={rule!r} is invalid: allowed {_REJECTION_RULES}")
    return jnp.sum(per_elem, axis=(-2, -1))


def select_candidates(key: Array, log_scores: Array, num_keep: int, selection: str = "gumbel") -> Array:
    """Indices of the ``num_keep`` candidates kept by pseudo-rejection (spec §3.2).

    ``"gumbel"``: proportional to g without replacement (Gumbel-top-k: the N largest log g + Gumbel);
    ``"top"``: the N largest log g; ``"replacement"``: N draws with replacement, proportional to g (Honda).
    """
    if selection == "gumbel":
        perturbed = log_scores + jax.random.gumbel(key, log_scores.shape, log_scores.dtype)
        return jax.lax.top_k(perturbed, num_keep)[1]
    if selection == "top":
        return jax.lax.top_k(log_scores, num_keep)[1]
    if selection == "replacement":
        return jax.random.categorical(key, log_scores, shape=(num_keep,))
    raise ValueError(f"selection={selection!r} is invalid: allowed {_SELECTIONS}")


def time_shift(x: Array) -> Array:
    """Advance a [H, ...] sequence by one control step: drop t = 0, repeat the last element (spec §3.7)."""
    return jnp.concatenate([x[1:], x[-1:]], axis=0)


def _sanitize_returns(returns: Array) -> Array:
    """Non-finite returns (a diverging model) count as the worst finite one (guard [I])."""
    finite = jnp.isfinite(returns)
    worst = jnp.min(jnp.where(finite, returns, jnp.inf))
    return jnp.where(finite, returns, jnp.where(jnp.any(finite), worst, 0.0))


# --------------------------------------------------------------------------------------------------
# The planner
# --------------------------------------------------------------------------------------------------


def accel_mppi(config: AccelMPPIConfig = AccelMPPIConfig(), action_dim: int = 1) -> Planner:
    """AccelMPPI planner over ``[config.horizon, action_dim]`` action sequences (spec §2).

    Returns a :class:`Planner` with

    * ``init() -> PlannerState``: the first prior N(init_mean, init_scale²) for π⁺ and π⁻.
    * ``solve(state, returns_fn, key, num_iterations=None) -> (mean [H, m], new_state, info)``:
      one control step. ``returns_fn`` maps ``[N, H, m] -> [N]`` (predicted return of each sequence);
      pass model parameters through a ``jax.tree_util.Partial`` (or a closure inside your jitted function)
      so that new parameters do not recompile. ``num_iterations`` is a traced budget, clipped to
      ``[0, config.iterations]``; ``None`` runs ``config.iterations``. ``new_state`` is the warm-started
      prior of the next control step; ``info.scale`` is σ of the plan.
    * step-wise API for real-time host loops: ``begin(state, key) -> carry``,
      ``iterate(carry, returns_fn) -> carry`` (one iteration), ``finish(carry, state) -> (mean, new_state,
      info)``. k calls of ``iterate`` give the result of ``solve(..., num_iterations=k)``.
      See :func:`realtime_planner`.

    All functions are pure, jit- and vmap-compatible.
    """
    cfg = config
    if not isinstance(action_dim, int) or isinstance(action_dim, bool) or action_dim < 1:
        raise ValueError(f"action_dim={action_dim!r} is invalid: allowed an integer >= 1")
    if not isinstance(cfg, AccelMPPIConfig):
        raise ValueError(f"config={cfg!r} is invalid: allowed an AccelMPPIConfig")
    shape = (cfg.horizon, action_dim)
    lo, hi = cfg.action_low, cfg.action_high
    log_sigma_min = math.log(cfg.sigma_min)
    eta, beta, kappa, zeta = cfg.step_size, cfg.inverse_temperature, cfg.negative_ratio, cfg.slowdown_gain
    reverse = cfg.weighting == "reverse"

    def init() -> PlannerState:
        mean = jnp.full(shape, cfg.init_mean, jnp.float32)
        scale = jnp.full(shape, cfg.init_scale, jnp.float32)
        return PlannerState(mean, scale, mean, scale)

    def begin(state: PlannerState, key: Array) -> SolveCarry:
        # ACCEL-INIT (spec §3.6): y = v = φ(θ⁺₀), A = 0, α = 1; π⁻ starts from its own prior.
        mean = jnp.asarray(state.mean)
        dtype = mean.dtype
        log_scale = jnp.log(jnp.maximum(state.scale, cfg.sigma_min))
        return SolveCarry(
            k=jnp.zeros((), jnp.int32), key=key,
            y_mean=mean, y_log_scale=log_scale, v_mean=mean, v_log_scale=log_scale,
            accel_sum=jnp.zeros((), dtype), accel_weight=jnp.ones((), dtype),
            negative_mean=jnp.asarray(state.negative_mean, dtype),
            negative_scale=jnp.maximum(jnp.asarray(state.negative_scale, dtype), cfg.sigma_min),
            best_return=jnp.full((), -jnp.inf, dtype), mean_return=jnp.full((), -jnp.inf, dtype),
            best_actions=mean, noise_ratio=jnp.ones((), dtype))

    def iterate(c: SolveCarry, returns_fn: ReturnsFn) -> SolveCarry:
        dtype = c.y_mean.dtype
        k_sample, k_select = jax.random.split(jax.random.fold_in(c.key, c.k))

        # SAMPLING-POLICY: x = (1−λ)y + λv with λ = α/(A+α) (AGD+ linear coupling, §3.6); x = θ⁺ otherwise.
        if cfg.accelerate:
            lam = c.accel_weight / (c.accel_sum + c.accel_weight)
            x_mean = (1.0 - lam) * c.y_mean + lam * c.v_mean
            x_log_scale = (1.0 - lam) * c.y_log_scale + lam * c.v_log_scale
        else:
            x_mean, x_log_scale = c.y_mean, c.y_log_scale
        x_scale = jnp.exp(x_log_scale)

        # §3.1: sample and clip; the clipped values are used everywhere afterwards.
        eps = jax.random.normal(k_sample, (cfg.num_drawn,) + shape, dtype)
        candidates = jnp.clip(x_mean + x_scale * eps, lo, hi)

        # §3.2: pseudo-rejection before any model call.
        if cfg.rejection:
            log_g = rejection_log_scores(candidates, x_mean, x_scale, c.negative_mean, c.negative_scale,
                                         cfg.rejection_rule)
            kept = candidates[select_candidates(k_select, log_g, cfg.num_kept, cfg.selection)]
        else:
            kept = candidates

        returns = _sanitize_returns(jnp.asarray(returns_fn(kept), dtype).reshape(cfg.num_kept))
        scores = returns
        if cfg.normalize_returns:
            scores = (returns - jnp.mean(returns)) / jnp.maximum(jnp.std(returns), 1e-8)

        # §3.3 weights.
        if reverse:
            w_pos, w_neg, valid_pos, valid_neg = split_weights(scores, beta, kappa)
        else:
            w_pos, valid_pos = jax.nn.softmax(beta * scores), jnp.array(True)

        # §3.4: MD step of π⁺ from the sampling policy x; σ floor (§3.1 [I]).
        new_mean, new_scale, mean_hat = md_step(x_mean, x_scale, kept, w_pos, eta)
        new_mean = jnp.where(valid_pos, new_mean, x_mean)
        new_log_scale = jnp.where(valid_pos, jnp.log(jnp.maximum(new_scale, cfg.sigma_min)), x_log_scale)

        # §3.5: MD step of π⁻ from its own parameters, same samples, same η; not accelerated.
        if reverse:
            n_mean, n_scale, _ = md_step(c.negative_mean, c.negative_scale, kept, w_neg, eta)
            negative_mean = jnp.where(valid_neg, n_mean, c.negative_mean)
            negative_scale = jnp.where(valid_neg, jnp.maximum(n_scale, cfg.sigma_min), c.negative_scale)
        else:
            negative_mean, negative_scale = c.negative_mean, c.negative_scale

        # Noise share ν of the update (§3.6): sampling variance of μ̂ against the squared update.
        s2 = jnp.sum(jnp.square(w_pos)[:, None, None] * jnp.square(kept - mean_hat), axis=0)
        d2 = jnp.square(mean_hat - x_mean)
        den = s2 + d2
        nu = jnp.where(valid_pos, jnp.mean(jnp.where(den > 0.0, s2 / jnp.where(den > 0.0, den, 1.0), 1.0)),
                       1.0).astype(dtype)

        if cfg.accelerate:
            # ACCEL-UPDATE: Δ measured at x (dynamic mirror space); v stays in the box and above the floor,
            # so every convex combination (x, y) does too.
            alpha = c.accel_weight
            v_mean = jnp.clip(c.v_mean + alpha * (new_mean - x_mean), lo, hi)
            v_log_scale = jnp.maximum(c.v_log_scale + alpha * (new_log_scale - x_log_scale), log_sigma_min)
            accel_sum = c.accel_sum + alpha
            y_mean = (1.0 - lam) * c.y_mean + lam * v_mean
            y_log_scale = (1.0 - lam) * c.y_log_scale + lam * v_log_scale
            accel_weight = 1.0 + (1.0 - zeta * nu) * alpha
        else:
            y_mean, y_log_scale = new_mean, new_log_scale
            v_mean, v_log_scale = c.v_mean, c.v_log_scale
            accel_sum, accel_weight = c.accel_sum, c.accel_weight

        best = jnp.argmax(returns)
        return SolveCarry(
            k=c.k + 1, key=c.key, y_mean=y_mean, y_log_scale=y_log_scale, v_mean=v_mean,
            v_log_scale=v_log_scale, accel_sum=accel_sum, accel_weight=accel_weight,
            negative_mean=negative_mean, negative_scale=negative_scale,
            best_return=returns[best], mean_return=jnp.mean(returns), best_actions=kept[best],
            noise_ratio=nu)

    def finish(c: SolveCarry, state: PlannerState):
        # §3.8 output θ⁺* = θ(y); §3.7 warm start of both priors toward the (shifted) solution.
        mean = jnp.clip(c.y_mean, lo, hi)
        scale = jnp.maximum(jnp.exp(c.y_log_scale), cfg.sigma_min)
        shift = time_shift if cfg.time_shift else (lambda z: z)

        def warm(prior, solution):
            return prior + cfg.warm_start_ratio * (shift(solution) - prior)

        new_state = PlannerState(
            mean=jnp.clip(warm(state.mean, mean), lo, hi),
            scale=jnp.maximum(warm(state.scale, scale), cfg.sigma_min),
            negative_mean=warm(state.negative_mean, c.negative_mean),
            negative_scale=jnp.maximum(warm(state.negative_scale, c.negative_scale), cfg.sigma_min))
        info = SolveInfo(scale=scale, iterations=c.k, best_return=c.best_return, mean_return=c.mean_return,
                         best_actions=c.best_actions, negative_mean=c.negative_mean,
                         negative_scale=c.negative_scale, noise_ratio=c.noise_ratio)
        return mean, new_state, info

    def solve(state: PlannerState, returns_fn: ReturnsFn, key: Array, num_iterations=None):
        if num_iterations is None and cfg.unroll:
            carry = begin(state, key)
            for _ in range(cfg.iterations):
                carry = iterate(carry, returns_fn)
            return finish(carry, state)
        if num_iterations is None:
            budget = jnp.asarray(cfg.iterations, jnp.int32)
        else:
            budget = jnp.clip(jnp.asarray(num_iterations, jnp.int32), 0, cfg.iterations)
        carry = jax.lax.while_loop(lambda c: c.k < budget, lambda c: iterate(c, returns_fn),
                                   begin(state, key))
        return finish(carry, state)

    return Planner(init=init, solve=solve, begin=begin, iterate=iterate, finish=finish, config=cfg,
                   action_dim=action_dim)


def mppi(config: Optional[AccelMPPIConfig] = None, action_dim: int = 1) -> Planner:
    """Plain MPPI baseline planner (see :func:`mppi_config`); ``config`` defaults to ``mppi_config()``."""
    return accel_mppi(mppi_config() if config is None else config, action_dim)


# --------------------------------------------------------------------------------------------------
# Real-time host loop (robot: stop iterating when the control period runs out)
# --------------------------------------------------------------------------------------------------


class RealtimePlanner(NamedTuple):
    """Jitted step-wise functions plus a host-side deadline loop; see :func:`realtime_planner`."""
    begin: Callable[[PlannerState, Array], SolveCarry]
    iterate: Callable[[SolveCarry, Any], SolveCarry]
    finish: Callable[[SolveCarry, PlannerState], tuple]
    solve_until: Callable[..., tuple]


def realtime_planner(planner: Planner, returns_fn: Callable[[Any, Array], Array]) -> RealtimePlanner:
    """Real-time mode for hard-deadline host loops (paper ``app:mpc``: the robot sometimes stops before K).

    ``returns_fn(params, actions [N, H, m]) -> [N]``; ``params`` (the model parameters, any pytree) is a
    jit argument, so new parameters never recompile. ``solve_until(state, params, key, deadline, *,
    min_iterations=1, margin_s=0.0, iteration_time_s=0.0)`` runs iterations while the next one is
    predicted to end before ``deadline`` (a ``time.perf_counter()`` value) minus ``margin_s`` (reserve it for
    ``finish`` and sending the action), at most ``config.iterations``. The prediction is the slowest
    iteration of this call so far (``iteration_time_s`` before the first). Returns ``(mean, new_state, info,
    iteration_times_s)``; the result equals ``planner.solve(..., num_iterations=info.iterations)``.
    """
    begin = jax.jit(planner.begin)
    iterate = jax.jit(lambda carry, params: planner.iterate(carry, functools.partial(returns_fn, params)))
    finish = jax.jit(planner.finish)

    def solve_until(state, params, key, deadline, *, min_iterations=1, margin_s=0.0, iteration_time_s=0.0):
        carry = begin(state, key)
        times = []
        predicted = float(iteration_time_s)
        while len(times) < planner.config.iterations:
            if len(times) >= min_iterations and time.perf_counter() + predicted + margin_s > deadline:
                break
            t0 = time.perf_counter()
            carry = jax.block_until_ready(iterate(carry, params))
            times.append(time.perf_counter() - t0)
            predicted = max(predicted, times[-1])
        mean, new_state, info = finish(carry, state)
        return mean, new_state, info, times

    return RealtimePlanner(begin=begin, iterate=iterate, finish=finish, solve_until=solve_until)
