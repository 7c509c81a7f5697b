"""The baselines as policies of the rollout engine (:mod:`env.rollout`): PIBT, LaCAM and uniform random.

::

    from env.rollout import make_evaluation
    run = make_evaluation(env, PIBTPolicy(env.num_agents))
    metrics, done_step, _ = run(None, env.params, None, jax.random.split(key, 8))

None reads an observation (``observation_fov = None``), so their rollouts never compute one.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp

from flax import struct

from env.types import NUM_ACTIONS, EnvState
from experts import lacam, pibt

BASELINES = ("pibt", "random", "lacam")


@dataclasses.dataclass(frozen=True)
class PIBTPolicy:
    """The jittable PIBT expert (:mod:`experts.pibt`); state: its per-episode tie-breaks ``[B, N]``."""

    num_agents: int
    observation_fov: Optional[int] = None

    def init(self, keys: jax.Array) -> pibt.PIBTState:
        """Tie-breaks of B fresh episodes from ``keys [B]``."""
        return jax.vmap(pibt.init, in_axes=(0, None))(keys, self.num_agents)

    def act(self, params, env_params, env_states: EnvState, obs, state: pibt.PIBTState, keys: jax.Array,
            params_axis: Optional[int] = None):
        """One PIBT plan per environment: ``(actions [B, N], state, {})``; no randomness."""
        actions, state = jax.vmap(pibt.plan, in_axes=(params_axis, 0, 0))(env_params, env_states, state)
        return actions, state, {}


@dataclasses.dataclass(frozen=True)
class RandomPolicy:
    """Uniform over the five actions (a floor); stateless."""

    num_agents: int
    observation_fov: Optional[int] = None

    def init(self, keys: jax.Array) -> tuple:
        return ()

    def act(self, params, env_params, env_states: EnvState, obs, state, keys: jax.Array,
            params_axis: Optional[int] = None):
        """``(actions [B, N] drawn with the step's second policy key, (), {})``."""
        b = env_states.time.shape[0]
        actions = jax.random.randint(keys[1], (b, self.num_agents), 0, NUM_ACTIONS, dtype=jnp.int32)
        return actions, state, {}


@struct.dataclass
class LaCAMPlanState:
    """Per-environment state of :class:`LaCAMPolicy` (every leaf has a leading ``[B]`` axis)."""

    paths: jax.Array  # [B, T + 1, N, 2] int32 the current plan's configurations
    start: jax.Array  # [B] int32 env time at which paths[0] held; -1 before the first plan
    length: jax.Array  # [B] int32 steps of the plan usable from paths (0 when none was found)
    status: jax.Array  # [B] int32 lacam status of the last search (lacam.SOLVED, ...)
    expert: pibt.PIBTState  # [B] the PIBT fallback's tie-breaks


@dataclasses.dataclass(frozen=True)
class LaCAMPolicy:
    """LaCAM (:mod:`experts.lacam`) as a policy: plan to the current goals, follow the plan.

    * One-shot ``mapf`` (``replan_every=0``): one search at the first step (the whole episode's
      plan; its makespan must fit the episode to succeed), then each step executes the plan's
      next move; once the plan is done every agent stays on its goal.
    * Lifelong ``lmapf`` (``replan_every=k > 0``): a search to the agents' *current* goals at the
      first step and again after k executed steps (or when the plan ends sooner); in between it
      executes the plan's moves. An agent that reached its goal gets its next goal from the env
      but keeps following the plan (it waits on or moves past its old goal) until the replan.
    * Where no plan was found within the budget (``BUDGET``), or the executed plan is done, or
      the state is not the plan's (never, since plans are conflict-free and the env executes
      them exactly under both collision rules), the step falls back to PIBT
      (:func:`experts.pibt.plan`), which is conflict-free as well. A plan found but longer than
      ``config.max_length`` (``TOO_LONG``) is followed for its first ``max_length`` steps.

    The search runs inside the rollout (a ``lax.cond`` on "some environment needs a plan", so
    the other steps do not pay for it); ``planning=False`` compiles no search: the policy only
    follows plans put into its state by :meth:`with_plans` (benchmarks time the batched search
    on its own and then execute its plans in the env). Needs every agent to have a goal
    (``mapf``/``lmapf``; not ``mapd``'s idle agents).
    """

    num_agents: int
    config: lacam.LaCAMConfig = lacam.LaCAMConfig()
    replan_every: int = 0
    planning: bool = True
    observation_fov: Optional[int] = None

    def init(self, keys: jax.Array) -> LaCAMPlanState:
        """No plan yet (``start = -1``) and the PIBT fallback's tie-breaks from ``keys [B]``."""
        b, n, t = keys.shape[0], self.num_agents, self.config.max_length
        return LaCAMPlanState(paths=jnp.zeros((b, t + 1, n, 2), jnp.int32), start=jnp.full((b,), -1, jnp.int32),
                              length=jnp.zeros((b,), jnp.int32), status=jnp.zeros((b,), jnp.int32),
                              expert=jax.vmap(pibt.init, in_axes=(0, None))(keys, n))

    def with_plans(self, state: LaCAMPlanState, result: lacam.LaCAMResult, time: jax.Array) -> LaCAMPlanState:
        """``state`` holding the plans ``result [B]`` (from :func:`experts.lacam.solve`, vmapped),
        whose ``paths[0]`` is the configuration at env time ``time [B]``."""
        usable = (result.status == lacam.SOLVED) | (result.status == lacam.TOO_LONG)
        length = jnp.where(usable, jnp.minimum(result.length, self.config.max_length), 0)
        return state.replace(paths=result.paths, start=jnp.asarray(time, jnp.int32), length=length.astype(jnp.int32),
                             status=result.status)

    def act(self, params, env_params, env_states: EnvState, obs, state: LaCAMPlanState, keys: jax.Array,
            params_axis: Optional[int] = None):
        """``(actions [B, N], state, {"lacam_status": [B] int32})``: the plan's move, else PIBT's."""
        t = env_states.time
        if self.planning:
            elapsed = t - state.start
            need = state.start < 0
            if self.replan_every > 0:
                need = need | (elapsed >= self.replan_every) | (elapsed >= state.length)

            def replan(s):
                result = jax.vmap(lacam.solve, in_axes=(params_axis, 0, 0, None))(
                    env_params, env_states.positions, env_states.goals, self.config)
                fresh = self.with_plans(s, result, t)
                return jax.tree.map(lambda a, b: jnp.where(need.reshape(need.shape + (1,) * (a.ndim - 1)), a, b), fresh, s)

            state = jax.lax.cond(jnp.any(need), replan, lambda s: s, state)
        step = t - state.start
        last = state.paths.shape[1] - 1
        here = jnp.take_along_axis(state.paths, jnp.clip(step, 0, last)[:, None, None, None], axis=1)[:, 0]
        follow = (state.start >= 0) & (step < state.length) & jnp.all(here == env_states.positions, axis=(1, 2))
        planned = jax.vmap(lacam.plan_actions)(state.paths, step)
        fallback, _ = jax.vmap(pibt.plan, in_axes=(params_axis, 0, 0))(env_params, env_states, state.expert)
        actions = jnp.where(follow[:, None], planned, fallback)
        return actions, state, {"lacam_status": state.status}


def baseline_policy(name: str, num_agents: int, lacam_config: Optional[lacam.LaCAMConfig] = None,
                    replan_every: int = 0):
    """``pibt`` (alias ``expert``), ``random`` or ``lacam`` as a policy object (``lacam_config``
    and ``replan_every`` configure :class:`LaCAMPolicy`)."""
    if name in ("pibt", "expert"):
        return PIBTPolicy(num_agents)
    if name == "random":
        return RandomPolicy(num_agents)
    if name == "lacam":
        return LaCAMPolicy(num_agents, lacam_config or lacam.LaCAMConfig(), replan_every)
    raise ValueError(f"unknown baseline policy {name!r} (one of {', '.join(BASELINES)})")
