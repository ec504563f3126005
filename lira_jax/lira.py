"""The LiRA learning rule (Alg. 1, "Learning" half) as one jit-able ``train_step``.

Per minibatch {(s_i, a_i, s'_i, r_i, d_i)} replayed from the buffer (no computational graph stored):

1. d̂_i = HRG(ϖ(d|s_i; φ), d_i)                                   (eq:hrg)
2. d̄_i = GRL(d̂_i)                                                (gradient reversal)
3. Δ_i = Δ(s_i; η)                                                 (slack, Squmoid-bounded)
4. ℓ^m_i = −ln p_w(s'_i, r_i | s_i, a_i; θ)                        (disturbance-marginalized)
5. ℓ^a_i = −ln p_w(s'_i, r_i | s_i, a_i; d̄_i, θ)                  (disturbance-aware, RNF)
6. ℓ_i = λ ℓ^m_i + (1 − λ) ℓ^a_i
7. L^{θ,φ}, L^γ = MMB({ℓ_i}; γ)                                    (eq:mmb)
8. L^φ = β/N Σ_i [ln ϖ(d̂_i|s_i; φ) − ln ϖ(d̂_i)]                 (Monte-Carlo KL of eq:model_lira)
9. L^λ = −1/N Σ_i λ δ_i,  δ_i = ln p_w(·|d) − ln p_w(·) − ρ + Δ_i  (eq:light_robust)
10. L^η = 1/N Σ_i ℓ^Δ_i                                            (eq:slack)
11. minimise L^{θ,φ} + L^φ + L^λ + L^η + L^γ with AdaTerm; each loss carries gradient only into its
    own variables (stop-gradients below), so one backward pass serves all of them.

Conditions of the paper are presets (``preset``): ``nominal`` (λ = 1, β = ∞: the adversary is the
prior, d_max = 3σ0), ``full`` (λ = 0, β = 0), ``proposal`` (λ learned, β = 1e-3), ``proposal_state``
(state-dependent λ(s; ζ), β = 5e-3), and the ablations ``no_lira`` (no light-robust constraint: λ = 0
with the prior regularization β = 1e-3), ``no_rnf`` (standard conditional flow), ``no_hrg``
(likelihood-ratio gradient for the adversary) and ``no_mmb`` (mean of losses only, γ = 0).

Numbers that may differ between agents (ρ, β, d_max, σ0, ε, fixed λ/γ values and which of λ, γ and
the adversary learn) live in the ``LiRAHyper`` pytree inside the state, so e.g. nominal, full and
proposal × seeds run as one vmapped program; only ``LiRAConfig.structure()`` fields need separate
compiles.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from lira_jax import adversary as adv_lib
from lira_jax import checks, constraints
from lira_jax.model import WorldModel, gap_per_dim, log_prob_aware, log_prob_marginal, normalize_state
from lira_jax.nn import common_mlp, masked_mean
from lira_jax.optim import adaterm

sg = jax.lax.stop_gradient

FLOWS = ("odd", "transformable")
ADVERSARY_GRADIENTS = ("hrg", "score")
BOUNDED_REPRS = ("squmoid", "clip")
GAP_REDUCTIONS = ("sum", "mean")
KL_SAMPLES = ("buffer", "fresh")
CONDITIONS = ("nominal", "full", "proposal", "proposal_state", "no_lira", "no_rnf", "no_hrg", "no_mmb")


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LiRAConfig:
    """Hyperparameters of the learning rule. Paper values are the defaults (appendix "Learning conditions").

    Sizes: obs_dim, action_dim, disturbance_dim, reward_dim.
    Structure (separate compiles): flow ("odd" RNF | "transformable" for −RNF), adversary_gradient
      ("hrg" | "score" for −HRG), state_dependent_lambda, num_bins, rnf_bound, transformability,
      residual_model, learning_rate, adaterm_* options, kl_samples, skip_nonfinite.
      skip_nonfinite: a train step whose gradients or updated parameters/optimizer state are not all finite
        leaves the agent's state unchanged and is counted in the ``nonfinite`` metric (True, the default; a
        guard, not the paper: docs/deviations.md). False applies every step as it comes, as the paper's
        PyTorch code does (one NaN gradient then makes every later number of that agent NaN).
      kl_samples: where the Monte-Carlo KL of L^φ is evaluated — "buffer" (the paper, Alg. 1: at d̂, the
        stored disturbances through HRG) or "fresh" (an experiment, not the paper: at base points of the
        current adversary, reparameterized, one per minibatch row; needs adversary_gradient="hrg";
        docs/deviations.md). The adversarial term ℓ^a always uses the stored d.
      bounded_repr: how λ, γ and λ(s) are kept in [0, 1] — "squmoid" (λ = Squmoid(u) of a free u, as the slack;
        1 is never reached) or "clip" (a reading of the paper's "restricted within [0, 1]": the value itself,
        projected onto [0, 1] after every update, so 0 and 1 are reachable; λ(s) = clip(network output), the
        gradient passing where inside). A number per agent: both readings vmap in one program.
      gap_reduction: the light-robust gap as the sum of the per-dimension log-likelihood differences over the
        dimensions of y ("sum", eq:light_robust as written) or their mean ("mean": ρ and ε per dimension). It
        changes only the gap that the constraint sees — λ's residual δ, the slack's loss and its ε band — never the
        models' likelihoods ℓ^m, ℓ^a. A number per agent.
      gap_exclude: indices into y = [s', r] left out of the light-robust gap of eq:light_robust (the gap
        that λ, the slack Δ and the logged ``gap`` see); ``()`` = every dimension (the paper). An experiment,
        not the paper (docs/deviations.md): e.g. the worm's observation dimensions that copy the previous
        disturbance (``sweep --set gap_exclude=prev_disturbance``). The models' likelihoods keep every
        dimension.
    Numbers (vmappable across agents):
      rho: tolerance ρ ≥ 0 of eq:light_robust (paper 1.5).
      beta: prior regularization gain β ≥ 0 (1e-3 scalar λ, 5e-3 state-dependent λ); ``math.inf``
        replaces the adversary by its prior (the Nominal condition).
      d_max: box bound of the disturbance, > 0 (normalized units; 3σ0 for Nominal, 15σ0 = 1 otherwise).
      sigma0: prior scale σ0 > 0 (0.2/3 of the tail's maximum torque).
      epsilon: ε > 0 of the ε-insensitive slack loss (paper 0.1).
      lam: ``None`` = λ learned (starting at ``lambda_init``), or a fixed value in [0, 1].
      gamma: ``None`` = γ learned (starting at ``gamma_init`` ≈ 0), or a fixed value in [0, 1].
      slack_max: upper bound of the slack Δ ∈ (0, slack_max); ``None`` = ρ (docs/deviations.md).
    """

    obs_dim: int
    action_dim: int
    disturbance_dim: int
    reward_dim: int = 1
    # structure
    flow: str = "odd"
    adversary_gradient: str = "hrg"
    kl_samples: str = "buffer"
    state_dependent_lambda: bool = False
    num_bins: int = 8
    rnf_bound: float = 3.0
    transformability: float = 0.99
    residual_model: bool = True
    learning_rate: float = 1e-3
    skip_nonfinite: bool = True
    # fixed data statistics for input/output normalization (tuples; empty = none; docs/deviations.md)
    input_shift: tuple = ()
    input_scale: tuple = ()
    output_scale: tuple = ()
    gap_exclude: tuple = ()
    bounded_repr: str = "squmoid"
    gap_reduction: str = "sum"
    # numbers
    rho: float = 1.5
    beta: float = 1e-3
    d_max: float = 1.0
    sigma0: float = 0.2 / 3
    epsilon: float = 0.1
    lam: Optional[float] = None
    lambda_init: float = 0.5
    gamma: Optional[float] = None
    gamma_init: float = 0.01
    slack_max: Optional[float] = None

    def __post_init__(self):
        need = checks.fields(self)

        for f in ("obs_dim", "action_dim", "disturbance_dim", "reward_dim", "num_bins"):
            v = getattr(self, f)
            need(isinstance(v, int) and not isinstance(v, bool) and v >= 1, f, "an integer >= 1")
        need(self.num_bins >= 2, "num_bins", "an integer >= 2")
        need(self.flow in FLOWS, "flow", FLOWS)
        need(self.adversary_gradient in ADVERSARY_GRADIENTS, "adversary_gradient", ADVERSARY_GRADIENTS)
        need(self.kl_samples in KL_SAMPLES, "kl_samples", KL_SAMPLES)
        need(self.bounded_repr in BOUNDED_REPRS, "bounded_repr", BOUNDED_REPRS)
        need(self.gap_reduction in GAP_REDUCTIONS, "gap_reduction", GAP_REDUCTIONS)
        need(isinstance(self.skip_nonfinite, bool), "skip_nonfinite", "True or False")
        if self.kl_samples == "fresh" and self.adversary_gradient != "hrg":
            raise ValueError("LiRAConfig.kl_samples='fresh' reparameterizes samples of the adversary and needs "
                             f"adversary_gradient='hrg'; got {self.adversary_gradient!r}")
        need(_finite(self.rnf_bound) and self.rnf_bound > 0, "rnf_bound", "a finite number > 0")
        need(_finite(self.transformability) and 0.0 <= self.transformability < 1.0,
             "transformability", "a number in [0, 1)")
        need(_finite(self.learning_rate) and self.learning_rate > 0, "learning_rate", "a finite number > 0")
        need(_finite(self.rho) and self.rho >= 0, "rho", "a finite number >= 0")
        need(_num(self.beta) and not math.isnan(self.beta) and self.beta >= 0, "beta",
             "a number >= 0 (math.inf: adversary replaced by the prior)")
        need(_finite(self.d_max) and self.d_max > 0, "d_max", "a finite number > 0")
        need(_finite(self.sigma0) and self.sigma0 > 0, "sigma0", "a finite number > 0")
        need(_finite(self.epsilon) and self.epsilon > 0, "epsilon", "a finite number > 0")
        need(self.lam is None or (_finite(self.lam) and 0.0 <= self.lam <= 1.0), "lam",
             "None (learned) or a number in [0, 1]")
        need(_finite(self.lambda_init) and 0.0 < self.lambda_init < 1.0, "lambda_init", "a number in (0, 1)")
        need(self.gamma is None or (_finite(self.gamma) and 0.0 <= self.gamma <= 1.0), "gamma",
             "None (learned) or a number in [0, 1]")
        need(_finite(self.gamma_init) and 0.0 < self.gamma_init < 1.0, "gamma_init", "a number in (0, 1)")
        need(self.slack_max is None or (_finite(self.slack_max) and self.slack_max > 0), "slack_max",
             "None (= rho) or a finite number > 0")
        for f, n in (("input_shift", self.obs_dim), ("input_scale", self.obs_dim),
                     ("output_scale", self.obs_dim + self.reward_dim)):
            v = getattr(self, f)
            need(isinstance(v, tuple) and (len(v) == 0 or len(v) == n) and all(_finite(x) for x in v),
                 f, f"an empty tuple or a tuple of {n} finite numbers")
        for f in ("input_scale", "output_scale"):
            need(all(x > 0 for x in getattr(self, f)), f, "positive numbers")
        y_dim = self.obs_dim + self.reward_dim
        need(isinstance(self.gap_exclude, tuple) and len(set(self.gap_exclude)) == len(self.gap_exclude)
             and all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < y_dim for i in self.gap_exclude)
             and len(self.gap_exclude) < y_dim,
             "gap_exclude", f"a tuple of distinct integers in [0, {y_dim}) that leaves at least one dimension")
        need(not self.input_shift or self.input_scale, "input_shift", "empty unless input_scale is given")
        if self.state_dependent_lambda and self.lam is not None:
            raise ValueError("LiRAConfig.state_dependent_lambda=True needs lam=None (a learned λ(s; ζ)); "
                             f"got lam={self.lam!r}")
        if self.slack_max is None and self.rho == 0 and self.lam is None:
            raise ValueError("LiRAConfig.slack_max: with rho=0 the default slack bound (= rho) is 0; "
                             "give slack_max > 0")

    @property
    def learns_adversary(self) -> bool:
        return math.isfinite(self.beta)

    def structure(self) -> tuple:
        """The fields that change the compiled program; configs with equal structure can be vmapped."""
        names = ("obs_dim", "action_dim", "disturbance_dim", "reward_dim", "flow", "adversary_gradient",
                 "kl_samples", "state_dependent_lambda", "num_bins", "rnf_bound", "transformability",
                 "residual_model", "learning_rate", "input_shift", "input_scale", "output_scale", "gap_exclude",
                 "skip_nonfinite")
        return tuple((n, getattr(self, n)) for n in names)

    def hyper(self) -> "LiRAHyper":
        """The numeric part as a pytree (one agent)."""
        f = lambda x: jnp.asarray(x, jnp.float32)
        slack_max = self.rho if self.slack_max is None else self.slack_max
        return LiRAHyper(
            rho=f(self.rho),
            beta=f(self.beta if self.learns_adversary else 0.0),
            d_max=f(self.d_max),
            sigma0=f(self.sigma0),
            epsilon=f(self.epsilon),
            slack_max=f(max(slack_max, 1e-6)),
            learn_adversary=f(1.0 if self.learns_adversary else 0.0),
            learn_lambda=f(1.0 if self.lam is None else 0.0),
            lambda_fixed=f(self.lambda_init if self.lam is None else self.lam),
            lambda_init=f(self.lambda_init),
            learn_gamma=f(1.0 if self.gamma is None else 0.0),
            gamma_fixed=f(self.gamma_init if self.gamma is None else self.gamma),
            gamma_init=f(self.gamma_init),
            clip_bounded=f(1.0 if self.bounded_repr == "clip" else 0.0),
            gap_scale=f(1.0 if self.gap_reduction == "sum"
                        else 1.0 / (self.obs_dim + self.reward_dim - len(self.gap_exclude))),
        )


def _num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _finite(x) -> bool:
    return _num(x) and math.isfinite(x)


@flax.struct.dataclass
class LiRAHyper:
    """Per-agent numbers of the learning rule (pytree leaves; stack them to vmap conditions)."""

    rho: jax.Array
    beta: jax.Array
    d_max: jax.Array
    sigma0: jax.Array
    epsilon: jax.Array
    slack_max: jax.Array
    learn_adversary: jax.Array
    learn_lambda: jax.Array
    lambda_fixed: jax.Array
    lambda_init: jax.Array
    learn_gamma: jax.Array
    gamma_fixed: jax.Array
    gamma_init: jax.Array
    clip_bounded: jax.Array  # 1: λ, γ, λ(s) clipped onto [0, 1] (bounded_repr="clip"); 0: Squmoid
    gap_scale: jax.Array  # 1 (gap_reduction="sum") or 1 / the gap's dimensions ("mean")


def preset(condition: str, obs_dim: int, action_dim: int, disturbance_dim: int, reward_dim: int = 1,
           **overrides) -> LiRAConfig:
    """The paper's conditions (section "Numerical verification", "Ablation tests") as configs.

    ``overrides`` replace any field (e.g. ``rho=1.0``), validated like the config itself.
    """
    condition, readings = parse_condition(condition) if "@" in condition else (condition, {})
    if condition not in CONDITIONS:
        raise ValueError(f"condition: got {condition!r}; allowed: {CONDITIONS}")
    overrides = {**readings, **overrides}
    sigma0 = overrides.get("sigma0", 0.2 / 3)
    base = dict(obs_dim=obs_dim, action_dim=action_dim, disturbance_dim=disturbance_dim,
                reward_dim=reward_dim, sigma0=sigma0, d_max=15.0 * sigma0)
    table = {
        "nominal": dict(lam=1.0, beta=math.inf, d_max=3.0 * sigma0),
        "full": dict(lam=0.0, beta=0.0),
        "proposal": dict(lam=None, beta=1e-3),
        "proposal_state": dict(lam=None, beta=5e-3, state_dependent_lambda=True),
        "no_lira": dict(lam=0.0, beta=1e-3),
        "no_rnf": dict(lam=None, beta=1e-3, flow="transformable"),
        "no_hrg": dict(lam=None, beta=1e-3, adversary_gradient="score"),
        "no_mmb": dict(lam=None, beta=1e-3, gamma=0.0),
    }
    kwargs = {**base, **table[condition], **overrides}
    fields = {f.name for f in dataclasses.fields(LiRAConfig)}
    unknown = sorted(set(kwargs) - fields)
    if unknown:
        raise ValueError(f"preset overrides: unknown fields {unknown}; allowed: {sorted(fields)}")
    return LiRAConfig(**kwargs)


#: readings of the paper where it leaves a choice open (docs/deviations.md): LiRAConfig fields per name; a condition
#: written ``base@r1+r2`` is ``base`` with those readings (``parse_condition``); all are numbers, so they share a program
READINGS = {"clip": dict(bounded_repr="clip"), "mean": dict(gap_reduction="mean")}


def parse_condition(spec: str) -> tuple[str, dict]:
    """``"proposal@clip+mean"`` → ``("proposal", {fields of the readings})``; a bare condition has none."""
    base, sep, rest = spec.partition("@")
    names = rest.split("+") if sep else []
    if base not in CONDITIONS:
        raise ValueError(f"condition {spec!r}: unknown {base!r}; allowed: {', '.join(CONDITIONS)}")
    bad = [n for n in names if n not in READINGS]
    if (sep and not names) or bad or len(set(names)) != len(names):
        raise ValueError(f"condition {spec!r}: readings after '@' are distinct names from {', '.join(READINGS)}, "
                         "joined by '+'")
    out: dict = {}
    for n in names:
        out.update(READINGS[n])
    return base, out


def stack_hypers(hypers):
    """Stack per-agent ``LiRAHyper`` pytrees along a new leading agent axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *hypers)


# --------------------------------------------------------------------------------------------------
# State and data
# --------------------------------------------------------------------------------------------------
class Batch(NamedTuple):
    """A minibatch of stored transitions (no computational graph). ``mask`` marks valid rows."""

    s: jax.Array  # [N, obs_dim]
    a: jax.Array  # [N, action_dim]
    s_next: jax.Array  # [N, obs_dim]
    r: jax.Array  # [N, reward_dim]
    d: jax.Array  # [N, disturbance_dim]
    mask: jax.Array  # [N] bool


@flax.struct.dataclass
class LiRAState:
    params: Any  # {"model", "adversary", "slack", "lambda", "gamma"}
    opt_state: Any
    hyper: LiRAHyper
    step: jax.Array


class Learner(NamedTuple):
    """The learning rule as pure functions (optax-style factory output)."""

    config: LiRAConfig
    model: WorldModel
    adversary: adv_lib.Adversary
    init: Callable  # (key, hyper=None) -> LiRAState
    train_step: Callable  # (state, batch) -> (state, metrics)
    loss: Callable  # (params, hyper, batch, step=0) -> (total, metrics)
    disturb: Callable  # (params, hyper, s, key) -> d
    lambda_value: Callable  # (params, hyper, s) -> λ (scalar or per state)
    gamma_value: Callable  # (params, hyper) -> γ
    constraint_terms: Callable  # (params, hyper, batch) -> per-sample gap, Δ, δ, |δ| ≤ ε


def learner(config: LiRAConfig) -> Learner:
    """Build the learning rule for one structure; vmap ``init``/``train_step`` over agents."""
    if not isinstance(config, LiRAConfig):
        raise TypeError(f"learner: expected a LiRAConfig, got {type(config).__name__}")
    model = WorldModel(obs_dim=config.obs_dim, reward_dim=config.reward_dim, num_bins=config.num_bins,
                       flow=config.flow, bound=config.rnf_bound,
                       transformability=config.transformability, residual=config.residual_model,
                       input_shift=config.input_shift, input_scale=config.input_scale,
                       output_scale=config.output_scale)
    norm = functools.partial(normalize_state, config)  # the state as the adversary, Δ and λ(s) see it
    adversary = adv_lib.Adversary(disturbance_dim=config.disturbance_dim, num_bins=config.num_bins,
                                  transformability=config.transformability)
    slack_net = common_mlp(1)
    lambda_net = common_mlp(1, zero_init_output=True) if config.state_dependent_lambda else None
    optimizer = adaterm(learning_rate=config.learning_rate)

    def init(key, hyper: Optional[LiRAHyper] = None) -> LiRAState:
        hyper = config.hyper() if hyper is None else hyper
        k_model, k_adv, k_slack, k_lam = jax.random.split(key, 4)
        s = jnp.zeros((1, config.obs_dim))
        a = jnp.zeros((1, config.action_dim))
        d = jnp.zeros((1, config.disturbance_dim))
        params = {
            "model": model.init(k_model, s, a, d),
            "adversary": adversary.init(k_adv, s),
            "slack": slack_net.init(k_slack, s),
        }
        lam_raw = _raw_of(hyper.lambda_init, hyper)
        if lambda_net is None:
            params["lambda"] = lam_raw
        else:
            p = lambda_net.init(k_lam, s)
            # zero-initialised output: λ(s; ζ) = λ_init for every state at the start
            p = jax.tree_util.tree_map_with_path(
                lambda path, x: x + lam_raw if _is_output_bias(path) else x, p)
            params["lambda"] = p
        params["gamma"] = _raw_of(hyper.gamma_init, hyper)
        return LiRAState(params=params, opt_state=optimizer.init(params), hyper=hyper,
                         step=jnp.zeros((), jnp.int32))

    def lambda_value(params, hyper, s):
        if lambda_net is None:
            learned = _value_of(params["lambda"], hyper)
        else:
            learned = _value_of(lambda_net.apply(params["lambda"], norm(s))[..., 0], hyper)
        return jnp.where(hyper.learn_lambda > 0, learned, hyper.lambda_fixed)

    def gamma_value(params, hyper):
        return jnp.where(hyper.learn_gamma > 0, _value_of(params["gamma"], hyper), hyper.gamma_fixed)

    def disturb(params, hyper, s, key):
        """d ~ ϖ(d | s; φ) for data collection (the prior N(0, σ0) clipped to d_max when β = ∞)."""
        k_flow, k_prior = jax.random.split(key)
        raw = adversary.apply(params["adversary"], norm(s))
        d_flow, _ = adv_lib.sample(adversary, raw, k_flow, hyper.d_max)
        d_prior = adv_lib.prior_sample(k_prior, d_flow.shape, hyper.sigma0, hyper.d_max)
        return jnp.where(hyper.learn_adversary > 0, d_flow, d_prior)

    def _terms(params, hyper, s, y, loc, scale, raw_rnf, lp_a, lp_m):
        """(gap, Δ, δ) per sample from the models' outputs: the gap stopped, Δ with its graph to η."""
        gap = constraints.light_robust_gap(lp_a, lp_m)
        if config.gap_exclude:  # an experiment (docs/deviations.md): the gap without these dimensions of y
            ex = np.asarray(config.gap_exclude)
            gap = gap - jnp.sum(gap_per_dim(model, y[..., ex], loc[..., ex], scale[..., ex], raw_rnf[..., ex, :]),
                                axis=-1)
        gap = sg(gap) * hyper.gap_scale
        delta = constraints.slack(slack_net.apply(params["slack"], norm(s))[..., 0], hyper.slack_max)
        return gap, delta, constraints.light_robust_residual(gap, hyper.rho, delta)

    def constraint_terms(params, hyper: LiRAHyper, batch: Batch):
        """Per-sample light-robust terms of eq:light_robust at the stored disturbances: ``{"gap", "slack",
        "residual", "in_band"}`` (the gap as λ sees it, i.e. without ``config.gap_exclude``; Δ(s; η);
        δ = gap − ρ + Δ; |δ| ≤ ε, the rows where eq:slack's loss shrinks Δ). The values the loss uses."""
        y = jnp.concatenate([batch.s_next, batch.r], axis=-1)
        loc, scale = model.apply(params["model"], batch.s, batch.a, method=WorldModel.marginal)
        raw_rnf = model.apply(params["model"], batch.d, method=WorldModel.rnf_params)
        lp_a = log_prob_aware(model, y, loc, scale, raw_rnf)
        gap, delta, residual = _terms(params, hyper, batch.s, y, loc, scale, raw_rnf, lp_a,
                                      log_prob_marginal(y, loc, scale))
        return {"gap": gap, "slack": delta, "residual": residual,
                "in_band": constraints.in_band(residual, hyper.epsilon)}

    def loss(params, hyper: LiRAHyper, batch: Batch, step=0):
        """The total loss of Alg. 1 and its metrics; ``step`` (the train step) only places the base points of
        ``kl_samples="fresh"``. Rows outside ``batch.mask`` are zeroed first (:func:`valid_rows`)."""
        batch = valid_rows(batch)
        mask = batch.mask
        learn_adv = hyper.learn_adversary > 0
        y = jnp.concatenate([batch.s_next, batch.r], axis=-1)
        loc, scale = model.apply(params["model"], batch.s, batch.a, method=WorldModel.marginal)

        # Adversary: HRG (eq:hrg) or the likelihood-ratio alternative (−HRG ablation)
        raw_adv = adversary.apply(params["adversary"], norm(batch.s))
        if config.adversary_gradient == "hrg":
            d_hat, log_q = adv_lib.hrg(adversary, raw_adv, batch.d, hyper.d_max)
            d_hat = jnp.where(learn_adv, d_hat, batch.d)  # prior adversary: no graph to φ
        else:
            d_hat = batch.d
            log_q = adv_lib.log_prob(adversary, raw_adv, batch.d, hyper.d_max)
        d_bar = constraints.grl(d_hat, jnp.float32(1.0))

        raw_rnf = model.apply(params["model"], d_bar, method=WorldModel.rnf_params)
        lp_m = log_prob_marginal(y, loc, scale)
        lp_a = log_prob_aware(model, y, loc, scale, raw_rnf)
        l_m, l_a = -lp_m, -lp_a

        lam = lambda_value(params, hyper, batch.s)  # scalar or [N]
        lam_n = jnp.broadcast_to(lam, l_m.shape)
        per_sample = sg(lam_n) * l_m + (1.0 - sg(lam_n)) * l_a
        gamma = gamma_value(params, hyper)
        mmb = constraints.mmb(per_sample, gamma, mask)

        # L^φ: Monte-Carlo KL to the prior (reparameterized through d̂ with HRG)
        if config.kl_samples == "fresh":
            z = adv_lib.base_points(batch.d.shape, step, hyper.d_max)
            d_kl, log_q_kl = adv_lib.reparameterized(adversary, raw_adv, z, hyper.d_max)
        else:
            d_kl, log_q_kl = d_hat, log_q
        log_prior = adv_lib.prior_log_prob(d_kl, hyper.sigma0)
        kl = adv_lib.kl_monte_carlo(log_q_kl, log_prior)
        kl_mean = masked_mean(kl, mask)
        if config.adversary_gradient == "hrg":
            loss_phi = hyper.beta * kl_mean
            loss_score = 0.0
        else:
            # Score-function gradients of both adversary objectives (batch-mean baselines):
            # the adversary ascends L^{θ,φ} through ℓ^a (weight ∂L^{θ,φ}/∂ℓ^a_i = w_i (1 − λ_i)) and
            # descends the KL term.
            w = sg(constraints.mmb_weights(per_sample, gamma, mask)) * (1.0 - sg(lam_n))
            adv_signal = w * (sg(l_a) - sg(masked_mean(l_a, mask)))
            kl_signal = sg(kl) - sg(kl_mean)
            adv_term = jnp.where(mask != 0, adv_signal * log_q * mask.astype(log_q.dtype), 0.0)
            loss_score = -jnp.sum(adv_term) + hyper.beta * masked_mean(kl_signal * log_q, mask)
            loss_phi = 0.0
        loss_adv = hyper.learn_adversary * (loss_phi + loss_score)

        # λ and the slack (eq:light_robust, eq:slack, Alg. 1)
        gap, delta, residual = _terms(params, hyper, batch.s, y, loc, scale, raw_rnf, lp_a, lp_m)
        loss_lambda = hyper.learn_lambda * constraints.lambda_loss(lam_n, residual, mask)
        loss_eta = hyper.learn_lambda * constraints.slack_loss(gap, hyper.rho, delta, lam_n,
                                                               hyper.epsilon, mask)
        loss_gamma = hyper.learn_gamma * mmb.gamma_loss

        total = mmb.loss + loss_adv + loss_lambda + loss_eta + loss_gamma
        metrics = {
            "loss": total,
            "l_m": masked_mean(l_m, mask),
            "l_a": masked_mean(l_a, mask),
            "gap": masked_mean(gap, mask),
            "lambda": masked_mean(lam_n, mask),
            "gamma": gamma,
            "slack": masked_mean(delta, mask),
            "residual": masked_mean(residual, mask),
            "kl": kl_mean,
            "mmb_mean": mmb.mean,
            "mmb_mid": mmb.midrange,
        }
        return total, metrics

    def train_step(state: LiRAState, batch: Batch):
        grads, metrics = jax.grad(loss, has_aux=True)(state.params, state.hyper, batch, state.step)
        # A minibatch with no valid row (padding at the end of an epoch) must not move anything.
        any_valid = jnp.any(batch.mask)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        params = _project(params, state.hyper, scalar_lambda=lambda_net is None)
        (params, opt_state), finite, apply = guarded_update(any_valid, config.skip_nonfinite, grads,
                                                            (params, opt_state), (state.params, state.opt_state))
        new_state = state.replace(params=params, opt_state=opt_state,
                                  step=state.step + apply.astype(jnp.int32))
        return new_state, {**metrics, **update_norms(state.params, params),
                           "nonfinite": (any_valid & ~finite).astype(jnp.float32),
                           "skipped": (any_valid & ~apply).astype(jnp.float32)}

    return Learner(config=config, model=model, adversary=adversary, init=init, train_step=train_step,
                   loss=loss, disturb=disturb, lambda_value=lambda_value, gamma_value=gamma_value,
                   constraint_terms=constraint_terms)


def _raw_of(value, hyper):
    """The free parameter whose bounded value is ``value``: itself when clipped, Squmoid's inverse otherwise."""
    return jnp.where(hyper.clip_bounded > 0, value, constraints.bounded_inverse(value))


def _value_of(raw, hyper):
    """λ or γ in [0, 1] from its free parameter (``LiRAConfig.bounded_repr``)."""
    return jnp.where(hyper.clip_bounded > 0, jnp.clip(raw, 0.0, 1.0), constraints.bounded(raw))


def _project(params, hyper, scalar_lambda: bool):
    """bounded_repr="clip": λ and γ projected back onto [0, 1] after the update (λ(s)'s output is clipped instead)."""
    clip = hyper.clip_bounded > 0
    out = dict(params)
    names = ("lambda", "gamma") if scalar_lambda else ("gamma",)
    for name in names:
        out[name] = jnp.where(clip, jnp.clip(params[name], 0.0, 1.0), params[name])
    return out


def update_norms(old, new) -> dict:
    """The applied update's size of the RNF (the world model's disturbance conditioner) and of the adversary:
    ``upd_rnf``, ``upd_adv`` (L2 norms over their parameters); shows whether (1 − λ) still moves them."""
    def norm(a, b):
        return optax.tree.norm(jax.tree.map(lambda x, y: x - y, b, a))

    return {"upd_rnf": norm(old["model"]["params"]["conditioner"], new["model"]["params"]["conditioner"]),
            "upd_adv": norm(old["adversary"], new["adversary"])}


def valid_rows(batch):
    """``batch`` (any NamedTuple with a ``mask`` [N] field) with every other field zeroed outside the mask: a NaN or
    inf in a masked row can then reach neither a loss, nor a gradient, nor the non-finite guard."""
    keep = batch.mask != 0

    def select(x):
        return jnp.where(keep.reshape(keep.shape + (1,) * (jnp.ndim(x) - keep.ndim)), x, jnp.zeros_like(x))

    return batch._replace(**{f: select(getattr(batch, f)) for f in batch._fields if f != "mask"})


COUNTED_METRICS = ("nonfinite", "skipped")  # train_step's per-step indicators: an epoch sums them, not averages


def guarded_update(valid, skip_nonfinite: bool, grads, new, old):
    """``(new or old, finite, applied)`` for one train step: ``new`` (the updated parameters and optimizer state)
    where the step is applied, else ``old``. A step is applied if its minibatch has a valid row and, with
    ``skip_nonfinite`` (LiRAConfig), every gradient and every new value is finite: a non-finite step would make every
    later number of the agent NaN. A finite step is the same update as without the guard (to float rounding: the
    check changes the compiled program)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves((grads, new))
              if jnp.issubdtype(x.dtype, jnp.inexact)]  # integer leaves (step counts) are finite
    finite = _unfused(jnp.all(jnp.stack(leaves))) if leaves else jnp.bool_(True)
    apply = _unfused(valid & finite) if skip_nonfinite else valid
    return jax.tree.map(lambda n, o: jnp.where(apply, n, o), new, old), finite, apply


def _unfused(pred):
    """``pred`` (a boolean array) unchanged, computed once instead of once per consumer.

    guarded_update's predicates are chains of cheap scalar operations over every leaf (the finiteness of each
    gradient and each new value, with the small leaves' updates inlined), and XLA duplicates cheap producers into
    every consumer's fusion: one ``where`` per parameter and optimizer-state leaf recomputed the whole chain once per
    leaf. A ``log`` (an expensive operation for XLA's fusion, on the CPU and the GPU) is not duplicated into
    consumers that broadcast it, so the chain is computed once (a much smaller program that compiles several times
    faster on a CPU). Exact: log(1) = 0 and log(0) = -inf."""
    return jnp.log(pred.astype(jnp.float32)) > -1.0


def _is_output_bias(path) -> bool:
    keys = [getattr(p, "key", None) for p in path]
    return "output" in keys and keys[-1] == "bias"
