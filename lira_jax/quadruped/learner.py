"""The quadruped's learning rule: q-VAE on the observation + LiRA on the latent state (app:quad, app:learn).

The 84-dim observation o is compressed by a q-VAE (q = 0.95, ``lira_jax.qvae``) to a 28-dim latent state
z = sg(μ_enc(o)); LiRA (``lira_jax.lira``, preset ``"proposal_state"``: state-dependent λ(s; ζ), β = 5e-3,
ρ = 1.5) learns the world model, the adversary, Δ, λ and γ on (z, a, z', r, d) with r = (r1, r2, r3, r4)
predicted as a vector (the planner's utility is their sum). "The state extracted by the encoder is fed
into the other modules after removing its computational graph" (app:learn), so the two losses touch
disjoint parameters; "The coefficients for all the terms to be minimized are set to be one", so the total
is L_qVAE + L_LiRA. Every parameter is optimized with AdaTerm in its default configuration.

One :func:`make` returns a :class:`QuadrupedLearner` of pure functions:

- ``init(key) -> QuadrupedState`` (a ``flax.struct`` pytree of arrays only: checkpoint with
  ``lira_jax.checkpoint.RunCheckpointer``; buffers through :func:`as_group`);
- ``train_step(state, batch: ObsBatch) -> (state, metrics)`` (jit-able; one minibatch);
- ``replay_epoch(state, buffer, key) -> (state, metrics)`` (host function: every stored transition once, in
  shuffled minibatches of 32, inside jitted ``lax.scan`` chunks, like ``lira_jax.train``);
- ``observe(state, obs, key) -> Observation`` (jitted: z, the adversary's d and its force in N, λ(z), the
  planner's parameters), plus the pieces ``encode``, ``disturb``, ``lambda_value``, ``plan_params``;
- ``returns_fn(plan_params, actions [N, H, 4]) -> [N]`` for ``lira_jax.mpc.realtime_planner``;
- buffer helpers ``buffer_init``, ``store``.

Why two optimizer updates per minibatch and not one over the joint parameters: AdaTerm's statistics are
per parameter leaf and the gradient of L_qVAE + L_LiRA with respect to the q-VAE (LiRA) parameters is the
gradient of L_qVAE (L_LiRA) alone, so updating the q-VAE with its own AdaTerm and LiRA with
``lira.train_step`` is the same step. Both losses see the parameters from before the step.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp
import optax

from lira_jax import buffer as buffer_lib
from lira_jax import checks
from lira_jax import replay as replay_lib
from lira_jax import lira, mpc
from lira_jax import qvae as qvae_lib
from lira_jax.model import mean_rollout_return
from lira_jax.optim import adaterm
from lira_jax.quadruped import ACTION_DIM, DISTURBANCE_DIM, LATENT_DIM, MAX_FORCE_N, REWARD_DIM
from lira_jax.quadruped import rewards as rewards_lib

__all__ = ["QuadrupedConfig", "default_lira_config", "make_config", "mpc_config", "ObsBatch", "Transition",
           "QuadrupedState", "Observation", "QuadrupedLearner", "make", "as_group", "from_group", "force_newton"]

#: Real-robot MPC of app:mpc: 256 candidates, H = 12 (3 walking steps), K = 4 iterations at most.
REAL_ROBOT_CANDIDATES = 256


def default_lira_config(condition: str = "proposal_state", **overrides) -> lira.LiRAConfig:
    """LiRA on the latent state: obs_dim = 28, action_dim = 4, disturbance_dim = 2, reward_dim = 4.

    ``"proposal_state"`` (the paper's real-robot condition: λ(s; ζ), β = 5e-3, ρ = 1.5, d_max = 1, σ0 = 0.2/3,
    i.e. a nominal 3σ0 = 30 N of the 150 N bound); other conditions (``"nominal"``, ``"full"``, ...) for
    comparisons.
    """
    return lira.preset(condition, LATENT_DIM, ACTION_DIM, DISTURBANCE_DIM, REWARD_DIM, **overrides)


@dataclass(frozen=True)
class QuadrupedConfig:
    """The quadruped learner (paper values by default).

    qvae: the q-VAE (84 → 28, q = 0.95).
    lira: the LiRA learning rule on the latent state; its obs_dim must equal ``qvae.latent_dim``.
    qvae_learning_rate: AdaTerm's learning rate for the q-VAE (AdaTerm default 1e-3; LiRA's is
      ``lira.learning_rate``).
    qvae_on_next: train the q-VAE on both o and o' of every replayed row (True) or on o only.
    batch_size: replay minibatch size (paper: at most 32).
    replay_chunk: minibatches per jitted ``lax.scan`` call of :meth:`QuadrupedLearner.replay_epoch`
      (the rest of an epoch runs in chunks of 8).
    """

    qvae: qvae_lib.QVAEConfig = qvae_lib.QVAEConfig()
    lira: lira.LiRAConfig = field(default_factory=default_lira_config)
    qvae_learning_rate: float = 1e-3
    qvae_on_next: bool = True
    batch_size: int = buffer_lib.PAPER_BATCH_SIZE
    replay_chunk: int = 32

    def __post_init__(self):
        need = checks.fields(self)
        need(isinstance(self.qvae, qvae_lib.QVAEConfig), "qvae", "a QVAEConfig")
        need(isinstance(self.lira, lira.LiRAConfig), "lira", "a LiRAConfig")
        checks.require(self.lira.obs_dim == self.qvae.latent_dim, "QuadrupedConfig", "lira.obs_dim",
                       self.lira.obs_dim, f"qvae.latent_dim = {self.qvae.latent_dim} (LiRA works on the latent state)")
        need(checks.is_real(self.qvae_learning_rate) and self.qvae_learning_rate > 0, "qvae_learning_rate",
             "a finite number > 0")
        need(isinstance(self.qvae_on_next, bool), "qvae_on_next", "True or False")
        for f in ("batch_size", "replay_chunk"):
            need(checks.is_int(getattr(self, f), 1), f, "an integer >= 1")


def make_config(condition: str = "proposal_state", *, lira_overrides: Optional[dict] = None,
                qvae_overrides: Optional[dict] = None, **fields) -> QuadrupedConfig:
    """A :class:`QuadrupedConfig` with the LiRA ``condition`` and field overrides, e.g.
    ``make_config(qvae_overrides=dict(input_shift=..., input_scale=...), batch_size=16)``."""
    q = qvae_lib.QVAEConfig(**(qvae_overrides or {}))
    lo = dict(lira_overrides or {})
    lc = lira.preset(condition, q.latent_dim, lo.pop("action_dim", ACTION_DIM),
                     lo.pop("disturbance_dim", DISTURBANCE_DIM), lo.pop("reward_dim", REWARD_DIM), **lo)
    return QuadrupedConfig(qvae=q, lira=lc, **fields)


def mpc_config(**overrides) -> mpc.AccelMPPIConfig:
    """AccelMPPI of the real-robot demonstration (app:mpc): 256 candidates, H = 12, K = 4, warm start."""
    return mpc.AccelMPPIConfig(**{"num_candidates": REAL_ROBOT_CANDIDATES, **overrides})


def force_newton(d):
    """The physical virtual force (N) of a normalized disturbance d ∈ [−1, 1]^2: 150 N × clip(d)."""
    return MAX_FORCE_N * jnp.clip(d, -1.0, 1.0)


# --------------------------------------------------------------------------------------------------
# Data and state
# --------------------------------------------------------------------------------------------------
class Transition(NamedTuple):
    """One stored row: raw observations (the latent is recomputed at every replay, since the encoder
    keeps learning), the executed action, r = (r1..r4), and the normalized disturbance actually applied."""

    s: Any  # [84] observation o
    a: Any  # [4]
    s_next: Any  # [84] next observation o'
    r: Any  # [4] rewards of app:quad computed from o'
    d: Any  # [2] normalized disturbance (force / 150 N)


class ObsBatch(NamedTuple):
    """A minibatch of stored transitions (observation space); ``mask`` marks valid rows."""

    obs: jax.Array  # [N, 84]
    a: jax.Array  # [N, 4]
    obs_next: jax.Array  # [N, 84]
    r: jax.Array  # [N, 4]
    d: jax.Array  # [N, 2]
    mask: jax.Array  # [N] bool


@flax.struct.dataclass
class QuadrupedState:
    """All learned state (arrays only; no typed PRNG keys, so orbax saves it as is)."""

    qvae: Any  # q-VAE parameters {"encoder", "decoder"}
    qvae_opt: Any  # AdaTerm state of the q-VAE
    lira: lira.LiRAState  # world model, adversary, Δ, λ(s; ζ), γ, their AdaTerm state, hyper-parameters
    noise_key: jax.Array  # uint32 key data of the q-VAE's reparameterization noise
    step: jax.Array  # int32: train steps taken (valid minibatches)


class Observation(NamedTuple):
    """What the host loop needs from one observation (output of :meth:`QuadrupedLearner.observe`)."""

    z: jax.Array  # [28] latent state sg(μ_enc(o))
    disturbance: jax.Array  # [2] d ~ ϖ(d | z; φ), normalized (store this)
    force_n: jax.Array  # [2] 150 N × d (send this)
    lam: jax.Array  # λ(z) (scalar)
    plan_params: Any  # the planner's ``params`` argument: (world-model parameters, z)


class QuadrupedLearner(NamedTuple):
    config: QuadrupedConfig
    qvae: qvae_lib.QVAE
    lira: lira.Learner
    init: Callable  # (key) -> QuadrupedState
    train_step: Callable  # (state, ObsBatch) -> (state, metrics)
    loss: Callable  # (state, ObsBatch) -> (total, metrics); total = L_qVAE + L_LiRA (no update)
    replay_epoch: Callable  # (state, buffer, key) -> (state, metrics {name: float})
    encode: Callable  # (state, obs) -> z
    disturb: Callable  # (state, z, key) -> d
    lambda_value: Callable  # (state, z) -> λ(z)
    plan_params: Callable  # (state, z) -> (model params, z)
    returns_fn: Callable  # (plan_params, actions [N, H, 4]) -> [N]
    observe: Callable  # jitted (state, obs, key) -> Observation
    buffer_init: Callable  # (capacity=102400) -> Buffer
    store: Callable  # (buffer, obs, a, obs_next, d, r=None) -> Buffer


def make(config: QuadrupedConfig = None) -> QuadrupedLearner:
    """Build the quadruped learner of ``config`` (default: the paper's, :class:`QuadrupedConfig`)."""
    config = QuadrupedConfig() if config is None else config
    if not isinstance(config, QuadrupedConfig):
        raise TypeError(f"quadruped.learner.make: expected a QuadrupedConfig, got {type(config).__name__}")
    cfg = config
    qv = qvae_lib.make(cfg.qvae)
    ll = lira.learner(cfg.lira)
    q_opt = adaterm(learning_rate=cfg.qvae_learning_rate)
    obs_dim = cfg.qvae.obs_dim
    ld = cfg.lira

    def init(key) -> QuadrupedState:
        k_q, k_l, k_n = jax.random.split(key, 3)
        qp = qv.init(k_q)
        return QuadrupedState(qvae=qp, qvae_opt=q_opt.init(qp), lira=ll.init(k_l),
                              noise_key=jax.random.key_data(k_n), step=jnp.zeros((), jnp.int32))

    def _qvae_inputs(batch: ObsBatch):
        if cfg.qvae_on_next:
            return (jnp.concatenate([batch.obs, batch.obs_next], axis=0),
                    jnp.concatenate([batch.mask, batch.mask], axis=0))
        return batch.obs, batch.mask

    def _latent_batch(qvae_params, batch: ObsBatch) -> lira.Batch:
        # sg(z): LiRA's losses never reach the encoder (app:learn).
        return lira.Batch(qv.latent(qvae_params, batch.obs), batch.a, qv.latent(qvae_params, batch.obs_next),
                          batch.r, batch.d, batch.mask)

    def _noise_key(state):
        return jax.random.fold_in(jax.random.wrap_key_data(state.noise_key), state.step)

    def loss(state: QuadrupedState, batch: ObsBatch):
        """L_qVAE + L_LiRA (coefficients 1) and all metrics, without updating anything."""
        batch = lira.valid_rows(batch)
        obs, mask = _qvae_inputs(batch)
        l_q, m_q = qv.loss(state.qvae, obs, _noise_key(state), mask)
        l_l, m_l = ll.loss(state.lira.params, state.lira.hyper, _latent_batch(state.qvae, batch))
        return l_q + l_l, _metrics(l_q + l_l, m_q, m_l)

    def train_step(state: QuadrupedState, batch: ObsBatch):
        """One minibatch: AdaTerm on the q-VAE's −q-ELBO and ``lira.train_step`` on (sg z, a, sg z', r, d).

        A minibatch without a valid row changes nothing (padding at the end of an epoch); masked rows are zeroed
        before anything uses them (``lira.valid_rows``).
        """
        batch = lira.valid_rows(batch)
        obs, mask = _qvae_inputs(batch)
        (l_q, m_q), g = jax.value_and_grad(qv.loss, has_aux=True)(state.qvae, obs, _noise_key(state), mask)
        updates, q_opt_state = q_opt.update(g, state.qvae_opt, state.qvae)
        q_params = optax.apply_updates(state.qvae, updates)
        valid = jnp.any(batch.mask)
        # a non-finite q-VAE step is skipped like a LiRA one (LiRAConfig.skip_nonfinite, lira.train_step)
        (q_params, q_opt_state), q_finite, q_apply = lira.guarded_update(
            valid, ll.config.skip_nonfinite, g, (q_params, q_opt_state), (state.qvae, state.qvae_opt))
        lira_state, m_l = ll.train_step(state.lira, _latent_batch(state.qvae, batch))
        new = state.replace(qvae=q_params, qvae_opt=q_opt_state, lira=lira_state,
                            step=state.step + valid.astype(jnp.int32))
        m = _metrics(l_q + m_l["loss"], m_q, m_l)
        m["nonfinite"] = jnp.maximum(m_l["nonfinite"], (valid & ~q_finite).astype(jnp.float32))
        m["skipped"] = jnp.maximum(m_l["skipped"], (valid & ~q_apply).astype(jnp.float32))
        return new, m

    def encode(state: QuadrupedState, obs):
        """z = sg(μ_enc(o)) for obs [..., 84] -> [..., 28]."""
        return qv.latent(state.qvae, obs)

    def disturb(state: QuadrupedState, z, key):
        """d ~ ϖ(d | z; φ) (normalized, |d| ≤ d_max = 1); ``force_newton(d)`` is the force to apply."""
        return ll.disturb(state.lira.params, state.lira.hyper, z, key)

    def lambda_value(state: QuadrupedState, z):
        """λ(z; ζ) (state-dependent) or the scalar λ, per latent state z [..., 28]."""
        return ll.lambda_value(state.lira.params, state.lira.hyper, z)

    def plan_params(state: QuadrupedState, z):
        return state.lira.params["model"], z

    def returns_fn(params, actions):
        """Σ_h Σ_k r̂_k over the mean rollout of the disturbance-marginalized model from z (AccelMPPI)."""
        model_params, z = params
        return mean_rollout_return(ll.model, model_params, z, actions)

    @jax.jit
    def observe(state: QuadrupedState, obs, key) -> Observation:
        z = encode(state, obs)
        d = disturb(state, z, key)
        return Observation(z=z, disturbance=d, force_n=force_newton(d), lam=lambda_value(state, z),
                           plan_params=plan_params(state, z))

    # ---------------------------------------------------------------------------------------------
    # Replay buffer and the one-epoch replay (Alg. 1 "Learning"; pattern of lira_jax.train)
    # ---------------------------------------------------------------------------------------------
    example = Transition(s=jnp.zeros(obs_dim), a=jnp.zeros(ld.action_dim), s_next=jnp.zeros(obs_dim),
                         r=jnp.zeros(ld.reward_dim), d=jnp.zeros(ld.disturbance_dim))

    def buffer_init(capacity: int = buffer_lib.PAPER_CAPACITY) -> buffer_lib.Buffer:
        return buffer_lib.init(capacity, example)

    def store(buf: buffer_lib.Buffer, obs, a, obs_next, d, r=None) -> buffer_lib.Buffer:
        """Append T transitions (leading axis T; pairs (o, o') that were really observed). ``r`` defaults to
        the rewards of app:quad computed from ``obs_next``."""
        obs_next = jnp.asarray(obs_next, jnp.float32)
        r = rewards_lib.rewards(obs_next) if r is None else r
        rows = Transition(s=obs, a=a, s_next=obs_next, r=r, d=d)
        rows = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), rows)
        return buffer_lib.add(buf, rows)

    replay_epoch = replay_lib.make_epoch(
        train_step, lambda rows, mask: ObsBatch(rows.s, rows.a, rows.s_next, rows.r, rows.d, mask), METRIC_KEYS,
        batch_size=cfg.batch_size, chunk=cfg.replay_chunk, agents_axis=False)
    # replay_epoch(state, buf, key) -> (state, epoch means of the metrics + train_steps, nonfinite_steps,
    # skipped_steps); every stored transition once, shuffled without replacement; ``state`` is donated

    return QuadrupedLearner(config=cfg, qvae=qv, lira=ll, init=jax.jit(init), train_step=train_step, loss=loss,
                            replay_epoch=replay_epoch, encode=encode, disturb=disturb,
                            lambda_value=lambda_value, plan_params=plan_params, returns_fn=returns_fn,
                            observe=observe, buffer_init=buffer_init, store=store)


#: Metric names of ``train_step`` / ``replay_epoch`` (LiRA's with ``lira_`` for its total loss).
METRIC_KEYS = ("loss", "lira_loss", "l_m", "l_a", "gap", "lambda", "gamma", "slack", "residual", "kl",
               "mmb_mean", "mmb_mid", "qvae_loss", "qvae_rec", "qvae_dq", "qvae_kl", "qvae_log_w", "qvae_w",
               "qvae_scale", "qvae_active", "qvae_rmse", "upd_rnf", "upd_adv")


def _metrics(total, m_q, m_l):
    m = {("lira_loss" if k == "loss" else k): v for k, v in m_l.items()}
    m.update(m_q)
    m["loss"] = total
    return m


# --------------------------------------------------------------------------------------------------
# Checkpoint adapters: RunCheckpointer stores buffers with a leading agent axis
# --------------------------------------------------------------------------------------------------
def as_group(buf: buffer_lib.Buffer) -> buffer_lib.Buffer:
    """One buffer as a group of one (leading axis 1), the layout ``RunCheckpointer`` saves."""
    return jax.tree.map(lambda x: jnp.asarray(x)[None], buf)


def from_group(buf: buffer_lib.Buffer) -> buffer_lib.Buffer:
    """Inverse of :func:`as_group`."""
    return jax.tree.map(lambda x: x[0], buf)
