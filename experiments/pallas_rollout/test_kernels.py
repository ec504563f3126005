"""The fused Pallas rollout kernel (experiments/pallas_rollout/kernels.py) computes model.mean_rollout_return
(interpreter, CPU). The tests marked ``lab`` take several seconds each on a 2-core CPU."""
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lira_jax import agent as agent_lib
from lira_jax import lira, mpc
from lira_jax.model import WorldModel, mean_rollout_return

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import kernels  # noqa: E402

OBS, ACT, DIST = 26, 4, 3


def _model_and_params(key, **fields):
    model = WorldModel(obs_dim=OBS, **fields)
    params = model.init(key, jnp.zeros(OBS), jnp.zeros(ACT), jnp.zeros(DIST))
    # perturb every leaf (the output layer and RMSNorm scales start at constants)
    leaves, tdef = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
    return model, jax.tree.unflatten(tdef, [x + 0.2 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])


STATS = dict(input_shift=tuple(np.linspace(-1, 1, OBS)), input_scale=tuple(np.linspace(0.5, 2, OBS)),
             output_scale=tuple(np.linspace(0.1, 1, OBS + 1)))


@pytest.mark.parametrize("fields", [STATS, {"residual": False}], ids=["normalized-residual", "raw-absolute"])
def test_kernel_equals_the_xla_rollout(fields):
    model, params = _model_and_params(jax.random.key(0), **fields)
    s0 = jax.random.normal(jax.random.key(1), (OBS,))
    actions = jax.random.uniform(jax.random.key(2), (40, 12, ACT), minval=-1, maxval=1)  # 40: not a block multiple
    ref = jax.jit(lambda p, s, a: mean_rollout_return(model, p, s, a))(params, s0, actions)
    out = jax.jit(lambda p, s, a: kernels.mean_rollout_return(model, p, s, a, block=16, interpret=True))(
        params, s0, actions)
    assert out.shape == (40,)
    assert float(jnp.std(ref)) > 1e-2  # the candidates' returns differ: a real comparison
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=2e-5, atol=2e-5 * float(jnp.max(jnp.abs(ref))))


@pytest.mark.lab
def test_kernel_vmaps_over_agents():
    model, _ = _model_and_params(jax.random.key(0), **STATS)
    params = jax.vmap(lambda k: _model_and_params(k, **STATS)[1])(jax.random.split(jax.random.key(3), 3))
    s0 = jax.random.normal(jax.random.key(4), (3, OBS))
    actions = jax.random.uniform(jax.random.key(5), (3, 32, 12, ACT), minval=-1, maxval=1)
    ref = jax.jit(jax.vmap(lambda p, s, a: mean_rollout_return(model, p, s, a)))(params, s0, actions)
    out = jax.jit(jax.vmap(lambda p, s, a: kernels.mean_rollout_return(model, p, s, a, block=16, interpret=True)))(
        params, s0, actions)
    scale = float(jnp.max(jnp.abs(ref)))
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=2e-5, atol=2e-5 * scale)
    assert float(jnp.max(jnp.abs(ref[0] - ref[1]))) > 1e-2 * scale  # the agents' models differ


@pytest.mark.lab
def test_agent_with_the_kernel_plans_like_the_xla_agent():
    cfg = lira.preset("proposal", OBS, ACT, DIST, **STATS)
    mcfg = mpc.AccelMPPIConfig(num_candidates=64, unroll=True)
    ref_agent = agent_lib.make(cfg, mcfg)
    ker_agent = agent_lib.make(cfg, mcfg, returns=kernels.returns(interpret=True))
    state = ref_agent.init(jax.random.key(0))
    s = jax.random.normal(jax.random.key(1), (OBS,))
    outs = [jax.jit(lambda p, h, pl, o, k, ag=ag: ag.act(p, h, pl, o, k, False))(
        state.lira.params, state.lira.hyper, state.planner, s, jax.random.key(2)) for ag in (ref_agent, ker_agent)]
    np.testing.assert_allclose(np.asarray(outs[1].action), np.asarray(outs[0].action), atol=1e-4)
    np.testing.assert_allclose(np.asarray(outs[1].predicted_return), np.asarray(outs[0].predicted_return),
                               rtol=1e-4)
    assert kernels.returns_of("xla") is None  # the agent's own (XLA) rollout
    with pytest.raises(ValueError, match="rollout"):
        kernels.returns_of("triton")


@pytest.mark.lab
@pytest.mark.parametrize("precision", ["highest", "TF32_TF32_F32_X3"])
def test_vmapped_agents_with_the_kernel_lower_for_cuda_through_triton(precision):
    """The training policy's case (the kernel vmapped over agents inside the planner) lowers for a GPU on this CPU
    machine, through Triton: jax >= 0.10 lowers a plain ``pallas_call`` to Mosaic GPU, which has no vmapped grids (that
    assertion is what the kernel's first GPU try met)."""
    import re

    cfg = lira.preset("proposal", OBS, ACT, DIST, **STATS)
    ag = agent_lib.make(cfg, mpc.AccelMPPIConfig(num_candidates=64, unroll=True), returns=kernels.returns())
    state = jax.vmap(ag.init)(jax.random.split(jax.random.key(0), 2))
    step = jax.jit(jax.vmap(lambda p, h, pl, o, k: ag.act(p, h, pl, o, k, True).action))
    args = (state.lira.params, state.lira.hyper, state.planner, jnp.zeros((2, OBS)),
            jax.random.split(jax.random.key(1), 2))
    triton = "__gpu$xla.gpu.triton"
    with jax.default_matmul_precision(precision):
        exported = jax.export.export(step, platforms=["cuda"],
                                     disabled_checks=[jax.export.DisabledSafetyCheck.custom_call(triton)])(*args)
    targets = set(re.findall(r"custom_call @([\w$.]+)", exported.mlir_module()))
    assert triton in targets, targets
    assert exported.out_avals[0].shape == (2, ACT)


def test_kernel_refuses_bad_blocks_and_other_architectures():
    model, params = _model_and_params(jax.random.key(0))
    with pytest.raises(ValueError, match="power of two"):
        kernels.mean_rollout_return(model, params, jnp.zeros(OBS), jnp.zeros((16, 12, ACT)), block=24)
    bad = {"params": {"base": {"dense_0": {}, "output": {}}}}
    with pytest.raises(ValueError, match="common architecture"):
        kernels.pack(model, bad)


def test_kernel_precision_follows_the_float32_accurate_matmul_presets_and_refuses_others():
    assert kernels.dot_precision("highest") == jax.lax.Precision.HIGHEST
    with jax.default_matmul_precision("TF32_TF32_F32_X3"):
        assert kernels.dot_precision() == jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3
    with jax.default_matmul_precision("bfloat16"):  # a lossy level is not followed: the kernel stays float32
        assert kernels.dot_precision() == jax.lax.Precision.HIGHEST
    model, params = _model_and_params(jax.random.key(0))
    with pytest.raises(ValueError, match="allowed"):
        kernels.mean_rollout_return(model, params, jnp.zeros(OBS), jnp.zeros((16, 12, ACT)), precision="tf32")


def test_the_fori_and_the_straight_line_kernel_agree():
    model, params = _model_and_params(jax.random.key(0), **STATS)
    s0 = jax.random.normal(jax.random.key(1), (OBS,))
    actions = jax.random.uniform(jax.random.key(2), (16, 12, ACT), minval=-1, maxval=1)
    outs = [jax.jit(lambda p, s, a, lp=lp: kernels.mean_rollout_return(model, p, s, a, block=16, interpret=True,
                                                                        loop=lp))(params, s0, actions)
            for lp in (True, False)]
    assert float(jnp.std(outs[0])) > 1e-2
    np.testing.assert_allclose(np.asarray(outs[0]), np.asarray(outs[1]), rtol=1e-5,
                               atol=1e-5 * float(jnp.max(jnp.abs(outs[1]))))
