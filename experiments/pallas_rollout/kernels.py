"""A fused Pallas kernel for the planner's model rollout (``model.mean_rollout_return``), for GPUs.

Why: on an H100 the policy step of 36 agents runs 387 kernels; the mean rollout of the
disturbance-marginalized model (H = 12 steps × K = 4 iterations × [Dense → RMSNorm → Squish] × 2 → Dense)
is 83 % of their time and most of the launch gaps between them
(``experiments/collect_diagnosis/results/profile_policy_gpu.md``). This kernel runs the whole H-step rollout of a
block of candidates in one program, the state and the hidden activations staying in registers, so one planner
iteration is one launch instead of ≈ 84. The H steps are one ``fori_loop`` body (Triton's scf.for): the
straight-line form (H copies, 48 float32 dots per program) did not finish compiling within 360 s on an H200
(``results/kernel_check_h200/`` beside this file).

What it computes is exactly ``model.mean_rollout_return`` (the same layers, RMSNorm over the real width,
Squish, output scaling and residual state update; float32 dots, by default at ``Precision.HIGHEST``; see
``PRECISIONS``), up to float rounding: the first layer's dot is split into a state part and an action part (Σ over [s, a] summed in
another order), and Triton's reductions and transcendental functions round differently from XLA's. The
widths are zero-padded to powers of two (Triton's tiles); padded units stay exactly zero.

``interpret=True`` runs the same kernel through the Pallas interpreter (any backend, slow): that is how the
tests check it on a CPU. An agent plans with it through ``agent.make(lira_cfg, mpc_cfg, returns=kernels.returns())``
(``returns(interpret=True)`` on a CPU); ``with_kernel.py`` beside this file runs a benchmark script that way. It is
correct on a GPU but slower than XLA's batched GEMMs (``results/pallas_check_h200/`` beside this file), so the
sweep does not use it.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from lira_jax.model import WorldModel
from lira_jax.nn import squish

ROLLOUTS = ("xla", "pallas", "pallas-interpret")


def _pow2(n: int, least: int = 16) -> int:
    p = least
    while p < n:
        p *= 2
    return p


def _pad(x, shape):
    return jnp.pad(x, [(0, s - d) for s, d in zip(shape, x.shape)])


def _check_model(model: WorldModel, base: dict):
    names = sorted(base)
    if names != ["dense_0", "dense_1", "norm_0", "norm_1", "output"]:
        raise ValueError("the Pallas rollout needs the paper's common architecture (2 hidden Dense layers with "
                         f"RMSNorm and Squish); the model's base network has layers {names}")


def pack(model: WorldModel, params) -> dict:
    """The base network's parameters for the kernel: split, zero-padded float32 arrays (no agent axis)."""
    base = params["params"]["base"]
    _check_model(model, base)
    o, r = model.obs_dim, model.reward_dim
    y = o + r
    w1 = base["dense_0"]["kernel"]
    m = w1.shape[0] - o
    hidden = w1.shape[1]
    sp, mp, hp = _pow2(y), _pow2(m), _pow2(hidden)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    row = lambda x, n: _pad(f32(x).reshape(1, -1), (1, n))  # noqa: E731
    out_scale = jnp.asarray(model.output_scale, jnp.float32) if model.output_scale else jnp.ones(y, jnp.float32)
    shift = jnp.asarray(model.input_shift, jnp.float32) if model.input_shift else jnp.zeros(o, jnp.float32)
    scale = jnp.asarray(model.input_scale, jnp.float32) if model.input_scale else jnp.ones(o, jnp.float32)
    # padded columns: shift 0 and scale 1, so a zero state column normalizes to zero
    scale_p = jnp.concatenate([scale, jnp.ones(sp - o, jnp.float32)]).reshape(1, sp)
    cols = jnp.arange(sp)
    return {
        "shift": row(shift, sp), "scale": scale_p,
        "w1s": _pad(f32(w1[:o]), (sp, hp)), "w1a": _pad(f32(w1[o:]), (mp, hp)), "b1": row(base["dense_0"]["bias"], hp),
        "g1": row(base["norm_0"]["scale"], hp),
        "w2": _pad(f32(base["dense_1"]["kernel"]), (hp, hp)), "b2": row(base["dense_1"]["bias"], hp),
        "g2": row(base["norm_1"]["scale"], hp),
        # only the location half of the output layer: the mean rollout never needs the scale
        "w3": _pad(f32(base["output"]["kernel"][:, :y]), (hp, sp)), "b3": row(base["output"]["bias"][:y], sp),
        "out_scale": row(out_scale, sp),
        "state_mask": (cols < o).astype(jnp.float32).reshape(1, sp),
        "reward_mask": ((cols >= o) & (cols < y)).astype(jnp.float32).reshape(1, sp),
    }


_ORDER = ("shift", "scale", "w1s", "w1a", "b1", "g1", "w2", "b2", "g2", "w3", "b3", "out_scale", "state_mask",
          "reward_mask")


def _kernel(s0_ref, a_ref, *refs, horizon, hidden, eps, residual, precision, loop):
    *w_refs, out_ref = refs
    r = dict(zip(_ORDER, w_refs))
    block = a_ref.shape[1]
    s0 = jnp.broadcast_to(s0_ref[...], (block, s0_ref.shape[1]))
    keep = 1.0 if residual else 0.0
    dot = functools.partial(jnp.dot, precision=precision, preferred_element_type=jnp.float32)

    def norm_act(h, g):
        ms = jnp.sum(h * h, axis=1, keepdims=True) / hidden  # padded units are 0: the mean over the real width
        return squish(h * jax.lax.rsqrt(ms + eps) * g)

    def step(t, carry):
        s, total = carry
        # the matrices are read where they are used, not held in registers across the steps
        x = (s - r["shift"][...]) / r["scale"][...]
        h = dot(x, r["w1s"][...]) + dot(a_ref[t], r["w1a"][...]) + r["b1"][...]
        h = norm_act(h, r["g1"][...])
        h = norm_act(dot(h, r["w2"][...]) + r["b2"][...], r["g2"][...])
        loc = (dot(h, r["w3"][...]) + r["b3"][...]) * r["out_scale"][...]
        total = total + jnp.sum(loc * r["reward_mask"][...], axis=1)
        return (keep * s + loc) * r["state_mask"][...], total

    carry = (s0, jnp.zeros((block,), jnp.float32))
    if loop:  # one compiled step body (scf.for): compile time independent of H
        carry = jax.lax.fori_loop(0, horizon, step, carry)
    else:  # H copies of the body, straight-line
        for t in range(horizon):
            carry = step(t, carry)
    out_ref[...] = carry[1]


#: dot precisions of the kernel: ``highest`` (float32 FMA dots, Triton's "ieee"; what XLA computes at
#: Precision.HIGHEST) and the float32-accurate tensor-core algorithms of ``--matmul-precision``
#: (``lax.DotAlgorithmPreset``): TF32 ×3 and bfloat16 ×6 splits of each operand.
PRECISIONS = ("highest", "TF32_TF32_F32_X3", "BF16_BF16_F32_X6")


def dot_precision(name: str | None = None):
    """The ``precision=`` of the kernel's dots for ``name`` (default: the current ``jax_default_matmul_precision``
    when it is one of ``PRECISIONS``, else ``highest``: the kernel never drops below float32 accuracy unasked)."""
    if name is None:
        cur = jax.config.jax_default_matmul_precision
        name = cur if cur in PRECISIONS else "highest"
    if name not in PRECISIONS:
        raise ValueError(f"precision={name!r} is invalid for the Pallas rollout: allowed {PRECISIONS}")
    if name == "highest":
        return jax.lax.Precision.HIGHEST
    return getattr(jax.lax.DotAlgorithmPreset, name)


def _triton_params(num_warps):
    """Triton compiler parameters. Always passed on a GPU: without them, jax >= 0.10 lowers ``pallas_call`` to
    Mosaic GPU (``jax_pallas_use_mosaic_gpu`` defaults to True), which has no vmapped grids (the agent axis)."""
    from jax.experimental.pallas import triton as pltriton

    return pltriton.CompilerParams(**({} if num_warps is None else {"num_warps": int(num_warps)}))


def mean_rollout_return(model: WorldModel, params, s0, actions, *, block: int = 64, interpret: bool = False,
                        num_warps=None, precision: str | None = None, loop: bool = True):
    """``model.mean_rollout_return`` as one Pallas kernel: s0 [obs_dim], actions [N, H, m] → returns [N].

    ``block`` candidates per program (a power of two ≥ 16; N is padded to a multiple). vmap it over agents
    (Pallas adds a grid axis). ``interpret``: run through the Pallas interpreter (CPU tests). ``num_warps``:
    Triton warps per program (default: Triton's). ``precision``: one of ``PRECISIONS`` (default: see
    ``dot_precision``). ``loop``: the H steps as one ``fori_loop`` body (default; the straight-line form, H
    copies of the body, did not finish compiling in 360 s for the 36-agent policy step on an H200).
    """
    if block < 16 or block & (block - 1):
        raise ValueError(f"block={block}: must be a power of two >= 16")
    prec = dot_precision(precision)
    n, horizon, m = actions.shape
    p = pack(model, params)
    sp, mp = p["w1s"].shape[0], p["w1a"].shape[0]
    if m > mp:
        raise ValueError(f"actions have {m} dims, the model's first layer takes {mp}")
    n_pad = -(-n // block) * block
    a = jnp.swapaxes(jnp.asarray(actions, jnp.float32), 0, 1)  # [H, N, m]: step t is a leading index
    a = _pad(a, (_pow2(horizon, 1), n_pad, mp))
    s0p = _pad(jnp.asarray(s0, jnp.float32).reshape(1, -1), (1, sp))
    hidden = params["params"]["base"]["dense_0"]["kernel"].shape[1]
    eps = 1e-6  # flax RMSNorm default, as in lira_jax.nn.MLP (norm_epsilon)
    full = lambda x: pl.BlockSpec(x.shape, lambda i: (0,) * x.ndim)  # noqa: E731
    weights = [p[k] for k in _ORDER]
    out = pl.pallas_call(
        functools.partial(_kernel, horizon=horizon, hidden=float(hidden), eps=eps, residual=model.residual,
                          precision=prec, loop=loop),
        out_shape=jax.ShapeDtypeStruct((n_pad,), jnp.float32),
        grid=(n_pad // block,),
        in_specs=[full(s0p), pl.BlockSpec((a.shape[0], block, mp), lambda i: (0, i, 0))] + [full(x) for x in weights],
        out_specs=pl.BlockSpec((block,), lambda i: (i,)),
        interpret=interpret,
        **({} if interpret else {"compiler_params": _triton_params(num_warps)}),
    )(s0p, a, *weights)
    return out[:n]


def returns(interpret: bool = False, **options):
    """The ``returns`` argument of ``lira_jax.agent.make``: ``(model, model_params, obs) -> returns_fn``, the planner's
    H-step returns of candidate action sequences ([N, H, a] -> [N]) by :func:`mean_rollout_return`. ``interpret``:
    through the Pallas interpreter (any backend, slow); ``options``: its ``block``, ``num_warps``, ``precision`` and
    ``loop``."""

    def make_returns(model: WorldModel, model_params, obs):
        return functools.partial(mean_rollout_return, model, model_params, obs, interpret=interpret, **options)

    return make_returns


def returns_of(rollout: str):
    """``agent.make``'s ``returns`` for a name of ``ROLLOUTS``: ``None`` (the XLA rollout, the default) for "xla",
    the kernel for "pallas", the kernel through the interpreter for "pallas-interpret"."""
    if rollout not in ROLLOUTS:
        raise ValueError(f"rollout={rollout!r} is invalid: allowed {ROLLOUTS}")
    return None if rollout == "xla" else returns(interpret=rollout == "pallas-interpret")
