"""AdaTerm (Ilboudo, Kobayashi & Matsubara, Neurocomputing 2023, arXiv 2201.06714) as an optax transformation.

The paper trains every network of LiRA with AdaTerm (appendix D). This is a port of the authors' torch
class ``AdaTerm`` (github kbys-t/adaterm, ``adaterm/adaterm.py`` at 9397e10), following the step order of
``spec/building-blocks.md`` §3.3. AdaTerm is Adam with a Student-t model of the gradient: each step gets
a robust weight ``tau = nu / (nu + D)`` in (0, 1], where ``D`` is the squared Mahalanobis distance of the
gradient from the running mean. Outlier gradients (large ``D``) barely move the statistics, and the
degrees of freedom ``nu`` are adapted online.

``D``, ``w``, ``tau`` and ``nu`` are **per-leaf scalars**: one ``jnp.mean`` over each leaf's elements, as the
reference does once per parameter tensor (§3.4). Leaves are never flattened together.

Numbers agree with the reference to ~1e-15 in float64 (``tests/test_optim.py``, fixtures in
``tests/fixtures``). Differences from the torch class are listed in ``docs/deviations.md``
(section "AdaTerm").
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax

__all__ = ["AdaTermState", "adaterm"]

# The reference takes these from torch.finfo(torch.float32) whatever the parameter dtype (§3.3).
_TINY = float(np.finfo(np.float32).tiny)
_NEG_LOG_TINY = -math.log(_TINY)  # 87.33654...

Scalar = Union[float, jax.Array]


class AdaTermState(NamedTuple):
    """State of :func:`adaterm` (a pytree; every field is vmap- and scan-safe).

    Fields that an option switches off are ``None`` (an empty pytree), so the state's structure is fixed
    by the static options only.
    """

    count: jax.Array  # int32 scalar: steps taken (t in §3.3)
    m: optax.Updates  # first moment, like params (torch: exp_avg)
    v: optax.Updates  # robust second central moment, like params (torch: exp_var)
    s: optax.Updates  # variance floor, like params, starts at eps^2 (torch: exp_eps)
    vmax: Optional[optax.Updates]  # running max of the denominator; None unless amsgrad
    nu: Optional[optax.Updates]  # degrees of freedom, one scalar per leaf; None when k_dof = inf
    c1: Optional[optax.Updates]  # adaptive bias-correction sums, one scalar per leaf; None unless
    c2: Optional[optax.Updates]  # adabias_corr


def _scalar_dtype(leaf) -> jnp.dtype:
    # Per-leaf scalars live in the leaf's float dtype (at least float32, e.g. for bfloat16 leaves).
    return jnp.promote_types(jnp.asarray(leaf).dtype, jnp.float32)


def _check(name: str, value: Any, ok: Callable[[float], bool], allowed: str, allow_bool: bool = False) -> Scalar:
    """A concrete hyperparameter as a Python float (weakly typed, so it never promotes a float32 state)
    after checking it; a traced one (e.g. vmapped over agents) unchanged and unchecked."""
    is_bool = isinstance(value, (bool, np.bool_))
    if value is None or isinstance(value, (str, bytes)) or (is_bool and not allow_bool):
        raise ValueError(f"adaterm: {name} must be {allowed}; got {value!r}")
    try:
        x = float(value)
    except jax.errors.ConcretizationTypeError:
        return value
    except (TypeError, ValueError):
        raise ValueError(f"adaterm: {name} must be a real scalar, {allowed}; got {value!r}") from None
    if not ok(x):
        raise ValueError(f"adaterm: {name} must be {allowed}; got {value!r}")
    return x


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"adaterm: {name} must be a bool (True or False); got {value!r}")
    return bool(value)


def adaterm(
    learning_rate: Union[Scalar, optax.Schedule] = 1e-3,
    b1: Scalar = 0.9,
    b2: Scalar = 0.9,
    eps: Scalar = 1e-5,
    weight_decay: Scalar = 0.0,
    amsgrad: Union[bool, Scalar] = False,
    ini_dof: Scalar = 0.0,
    uncentered: bool = False,
    adabias_corr: bool = False,
    k_dof: Scalar = 1.0,
    beta_dof: Scalar = 0.9,
) -> optax.GradientTransformation:
    """AdaTerm optimizer (spec/building-blocks.md §3), the optimizer of all LiRA networks (paper app. D).

    Args:
      learning_rate: step size (torch ``lr``), a number or an optax schedule evaluated at the step
        count before the step (optax convention: the first update uses ``schedule(0)``).
      b1, b2: base decays of the first moment and of the variance statistics (torch ``betas``), in [0, 1).
        The effective rates are ``tau * (1 - b)`` with the robust weight ``tau``.
      eps: scale of the variance floor ``s`` (starts at ``eps**2``, and ``delta >= eps**2``), > 0.
      weight_decay: coupled L2 decay, ``g <- g + weight_decay * p`` (needs ``params`` in ``update``), >= 0.
      amsgrad: False/0 off; True (= 1.0) keeps the running max of the denominator; a float in (0, 1)
        decays the running max by that factor each step before taking the max.
      ini_dof: initial degrees of freedom; ``nu_0 = max(k_dof + eps, ini_dof)``, >= 0.
      uncentered: add ``m**2`` to the denominator (uncentered second moment).
      adabias_corr: bias correction with the accumulated robust rates ``c = c (1 - tau) + tau`` instead
        of ``1 - b**t``.
      k_dof: lower bound scale of ``nu`` (``nu >= k_dof``), > 0; ``math.inf`` gives the Adam-like limit
        (``tau = 1``, no ``nu`` state, ``s`` stays ``eps**2``).
      beta_dof: decay of the ``nu`` update in [0, 1]; 1 freezes ``nu`` at its initial value.

    Numeric hyperparameters may also be JAX arrays, even tracers (e.g. one value per vmapped agent); they
    are then validated by nobody, and a traced ``k_dof``, ``beta_dof``, ``amsgrad`` or ``weight_decay``
    is taken as finite / < 1 / on / on, which gives the same numbers as the off values 0 (amsgrad,
    weight_decay) or 1 (beta_dof) would. ``uncentered`` and ``adabias_corr`` must be Python bools.

    Returns:
      An ``optax.GradientTransformation`` whose ``update(grads, state, params=None)`` returns the
      parameter increments (already ``-learning_rate * ...``; apply with ``optax.apply_updates``) and an
      :class:`AdaTermState`. Usable inside ``optax.chain``.

    Raises:
      ValueError: at construction, for an invalid concrete hyperparameter (before any compile).
    """
    schedule = callable(learning_rate)
    if not schedule:
        learning_rate = _check("learning_rate", learning_rate, lambda x: 0.0 <= x < math.inf,
                               "a finite number >= 0 or an optax schedule")
    b1 = _check("b1", b1, lambda x: 0.0 <= x < 1.0, "in [0, 1)")
    b2 = _check("b2", b2, lambda x: 0.0 <= x < 1.0, "in [0, 1)")
    eps = _check("eps", eps, lambda x: 0.0 < x < math.inf, "a finite number > 0")
    weight_decay = _check("weight_decay", weight_decay, lambda x: 0.0 <= x < math.inf, "a finite number >= 0")
    amsgrad = _check("amsgrad", amsgrad, lambda x: 0.0 <= x <= 1.0, "a bool or a decay in [0, 1]", allow_bool=True)
    ini_dof = _check("ini_dof", ini_dof, lambda x: 0.0 <= x < math.inf, "a finite number >= 0")
    uncentered = _check_bool("uncentered", uncentered)
    adabias_corr = _check_bool("adabias_corr", adabias_corr)
    k_dof = _check("k_dof", k_dof, lambda x: 0.0 < x, "a number > 0 or math.inf")
    beta_dof = _check("beta_dof", beta_dof, lambda x: 0.0 <= x <= 1.0, "in [0, 1]")

    # Static structure (§3.1's derived flags); a traced value takes the general branch.
    concrete = lambda x: isinstance(x, float)  # noqa: E731
    inf_dof = concrete(k_dof) and k_dof == math.inf
    optim_dof = not concrete(beta_dof) or beta_dof < 1.0
    use_wd = not concrete(weight_decay) or weight_decay != 0.0
    use_ams = not concrete(amsgrad) or amsgrad != 0.0
    ams_decay = amsgrad  # True -> 1.0: the running max is kept undecayed

    def cast(x, dt):
        return x if isinstance(x, float) else jnp.asarray(x).astype(dt)

    def init_fn(params):
        def scalar(value):
            return lambda p: jnp.full((), cast(value, _scalar_dtype(p)), _scalar_dtype(p))

        s0 = jax.tree.map(lambda p: jnp.full_like(p, cast(eps, jnp.asarray(p).dtype) ** 2), params)
        if inf_dof:
            nu0 = None
        else:
            nu0 = jax.tree.map(
                lambda p: jnp.maximum(cast(k_dof, _scalar_dtype(p)) + cast(eps, _scalar_dtype(p)),
                                      cast(ini_dof, _scalar_dtype(p))).astype(_scalar_dtype(p)),
                params)
        return AdaTermState(
            count=jnp.zeros((), jnp.int32),
            m=jax.tree.map(jnp.zeros_like, params),
            v=jax.tree.map(jnp.zeros_like, params),
            s=s0,
            vmax=jax.tree.map(jnp.zeros_like, params) if use_ams else None,
            nu=nu0,
            c1=jax.tree.map(scalar(0.0), params) if adabias_corr else None,
            c2=jax.tree.map(scalar(0.0), params) if adabias_corr else None,
        )

    def leaf_step(lr, t, g, m, v, s, vmax, nu, c1, c2, p):
        """One step of §3.3 for one leaf; returns (update, m, v, s, vmax, nu, c1, c2)."""
        out_dtype = g.dtype
        dt = m.dtype
        sd = _scalar_dtype(m)
        g = g.astype(dt)
        if use_wd:
            g = g + cast(weight_decay, dt) * p.astype(dt)
        e2 = cast(eps, sd) ** 2
        diff = jnp.square(g - m)  # with the OLD m
        if inf_dof:
            tau1, tau2 = 1.0 - cast(b1, sd), 1.0 - cast(b2, sd)
            delta = e2
        else:
            sig2 = v + s
            big_d = jnp.mean(diff / sig2).astype(sd)  # one scalar for the whole leaf
            delta = jnp.maximum((diff - big_d * sig2) / nu, e2)
            w = (nu + 1.0) / (nu + big_d)
            w_max = (nu + 1.0) / nu
            tau = w / w_max  # = nu / (nu + D)
            tau1, tau2 = tau * (1.0 - cast(b1, sd)), tau * (1.0 - cast(b2, sd))
            if optim_dof:
                kd_, eps_ = cast(k_dof, sd), cast(eps, sd)
                w_dof = w - jnp.log(jnp.maximum(w, _TINY))
                w_dof_max = jnp.maximum(w_max - jnp.log(w_max), _NEG_LOG_TINY)
                tau_dof = w_dof / w_dof_max * (1.0 - cast(beta_dof, sd))
                nu_tar = ((nu + 2.0) / (nu + 1.0) + nu) / w_dof * (1.0 - kd_ / nu) + (kd_ + eps_)
                nu = (1.0 - tau_dof) * nu + tau_dof * nu_tar  # from the OLD nu
        m = (1.0 - tau1) * m + tau1 * g
        v = (1.0 - tau2) * v + tau2 * diff
        s = (1.0 - tau2) * s + tau2 * delta
        if adabias_corr:
            c1 = c1 * (1.0 - tau1) + tau1
            c2 = c2 * (1.0 - tau2) + tau2
            bc1, bc2 = c1, c2
        else:
            tt = t.astype(sd)
            bc1, bc2 = 1.0 - cast(b1, sd) ** tt, 1.0 - cast(b2, sd) ** tt
        den = v + jnp.square(m) if uncentered else v  # NEW v and NEW m
        if use_ams:
            vmax = jnp.maximum(cast(ams_decay, dt) * vmax, den)
            den = vmax
        # s goes inside the sqrt and there is no extra eps, as in the reference.
        update = -cast(lr, dt) * ((m / bc1) / jnp.sqrt((den + s) / bc2))
        # Casts keep every state leaf in its init dtype (scan carries; bfloat16 leaves with f32 scalars).
        like = lambda x, d: None if x is None else jnp.asarray(x).astype(d)  # noqa: E731
        return (update.astype(out_dtype), like(m, dt), like(v, dt), like(s, dt), like(vmax, dt),
                like(nu, sd), like(c1, sd), like(c2, sd))

    def update_fn(updates, state, params=None):
        if use_wd and params is None:
            raise ValueError("adaterm: weight_decay != 0 needs the params: call update(grads, state, params)")
        lr = learning_rate(state.count) if schedule else learning_rate
        count = optax.safe_increment(state.count)
        treedef = jax.tree.structure(updates)
        n = treedef.num_leaves

        def leaves(tree):
            return [None] * n if tree is None else treedef.flatten_up_to(tree)

        results = [
            leaf_step(lr, count, *args)
            for args in zip(leaves(updates), leaves(state.m), leaves(state.v), leaves(state.s),
                            leaves(state.vmax), leaves(state.nu), leaves(state.c1), leaves(state.c2),
                            leaves(params) if use_wd else [None] * n)
        ]
        field = lambda i: treedef.unflatten([r[i] for r in results])  # noqa: E731
        new_state = AdaTermState(
            count=count,
            m=field(1),
            v=field(2),
            s=field(3),
            vmax=field(4) if use_ams else None,
            nu=None if inf_dof else field(5),
            c1=field(6) if adabias_corr else None,
            c2=field(7) if adabias_corr else None,
        )
        return field(0), new_state

    return optax.GradientTransformation(init_fn, update_fn)
