"""A LiRA agent: the learning rule (``lira``) composed with AccelMPPI (``mpc``).

Alg. 1's data collection for one control step:
- "Solve the action a ~ π(a|s; θ) by MPC": AccelMPPI on the mean rollout of the
  disturbance-marginalized model (sum of predicted rewards over H steps, ``model.mean_rollout_return``);
  during learning Gaussian exploration noise with the planner's optimized scale is added (appendix
  "MPC conditions"); at test time the plan's mean is executed.
- "Set the disturbance d ~ ϖ(d|s; φ)": the adversary (or the prior for Nominal), bounded by d_max.

All functions act on ONE agent; vmap them over agents (the training loop does).
"""
from __future__ import annotations

import functools
from typing import Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp

from lira_jax import lira, mpc
from lira_jax.model import mean_rollout_return


@flax.struct.dataclass
class AgentState:
    lira: lira.LiRAState
    planner: mpc.PlannerState


class StepOut(NamedTuple):
    action: jax.Array  # executed action [action_dim]
    disturbance: jax.Array  # the adversary's d [disturbance_dim]
    planner: mpc.PlannerState  # warm start for the next control step
    plan_scale: jax.Array  # σ of the first planned action [action_dim]
    predicted_return: jax.Array  # best predicted H-step return of the last MPC iteration


class Agent(NamedTuple):
    learner: lira.Learner
    planner: mpc.Planner
    init: Callable  # (key, hyper=None) -> AgentState
    act: Callable  # (params, hyper, planner_state, obs, key, explore) -> StepOut
    reset_planner: Callable  # (state) -> state with the planner back at N(0, I)


def make(lira_config: lira.LiRAConfig, mpc_config: mpc.AccelMPPIConfig = mpc.AccelMPPIConfig(),
         returns: Optional[Callable] = None) -> Agent:
    """``returns(model, model_params, obs) -> returns_fn``: the planner's H-step returns of candidate action
    sequences ([N, H, a] -> [N]); default: the mean rollout of the disturbance-marginalized model
    (``model.mean_rollout_return``). A replacement must compute the same function (e.g. a fused kernel)."""
    learner = lira.learner(lira_config)
    planner = mpc.accel_mppi(mpc_config, lira_config.action_dim)
    model = learner.model
    if returns is None:
        def make_returns(model, model_params, obs):
            return functools.partial(mean_rollout_return, model, model_params, obs, unroll=mpc_config.unroll)
    else:
        make_returns = returns
    lo, hi = mpc_config.action_low, mpc_config.action_high

    def init(key, hyper=None) -> AgentState:
        return AgentState(lira=learner.init(key, hyper), planner=planner.init())

    def act(params, hyper, planner_state, obs, key, explore) -> StepOut:
        """One control step from explicit pieces of the state (cheap to pass through jit each step)."""
        k_plan, k_noise, k_dist = jax.random.split(key, 3)
        returns_fn = make_returns(model, params["model"], obs)
        plan, planner_state, info = planner.solve(planner_state, returns_fn, k_plan)
        noise = info.scale[0] * jax.random.normal(k_noise, plan[0].shape)
        action = jnp.clip(plan[0] + jnp.where(explore, noise, 0.0), lo, hi)
        d = learner.disturb(params, hyper, obs, k_dist)
        return StepOut(action, d, planner_state, info.scale[0], info.best_return)

    def reset_planner(state: AgentState) -> AgentState:
        return state.replace(planner=planner.init())

    return Agent(learner=learner, planner=planner, init=init, act=act, reset_planner=reset_planner)
