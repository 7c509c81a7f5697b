"""The planners as policies of the rollout engine (:mod:`env.rollout`): PIBT, PIBT with swap, LaCAM
and uniform random. Build them by name with :func:`experts.registry.make_policy`::

    from env.rollout import make_evaluation
    from experts.registry import make_policy
    run = make_evaluation(env, make_policy("pibt", env))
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
from experts import lacam, pibt, pibt_swap

@dataclasses.dataclass(frozen=True)
class PIBTPolicy:
    """The jittable PIBT expert (:mod:`experts.pibt`); state: its per-episode tie-breaks ``[B, N]``.

    ``commit_order``: also return the order in which PIBT fixed the agents' moves
    (``extras["commit_order"] [B, N]``, :func:`experts.pibt.plan_with_order`); a SePar policy
    labelled by this teacher decodes in it without planning again."""

    num_agents: int
    observation_fov: Optional[int] = None
    commit_order: bool = False

    def init(self, keys: jax.Array) -> pibt.PIBTState:
        """Tie-breaks of B fresh episodes from ``keys [B]``."""
        return pibt.init_batch(keys, self.num_agents)

    def act(self, params, env_params, env_states: EnvState, obs, state: pibt.PIBTState, keys: jax.Array,
            params_axis: Optional[int] = None):
        """One PIBT plan per environment: ``(actions [B, N], state, extras)``; no randomness."""
        if self.commit_order:
            actions, order, state = jax.vmap(pibt.plan_with_order, in_axes=(params_axis, 0, 0))(
                env_params, env_states, state)
            return actions, state, {"commit_order": order}
        actions, state = jax.vmap(pibt.plan, in_axes=(params_axis, 0, 0))(env_params, env_states, state)
        return actions, state, {}


@dataclasses.dataclass(frozen=True)
class PIBTSwapPolicy:
    """PIBT with lacam3's swap operation (:mod:`experts.pibt_swap`): PIBT's tie-breaks and
    priorities, and agents that pass each other in corridors, so MAPD does not gridlock."""

    num_agents: int
    observation_fov: Optional[int] = None

    def init(self, keys: jax.Array) -> pibt.PIBTState:
        """Tie-breaks of B fresh episodes from ``keys [B]`` (PIBT's)."""
        return pibt.init_batch(keys, self.num_agents)

    def act(self, params, env_params, env_states: EnvState, obs, state: pibt.PIBTState, keys: jax.Array,
            params_axis: Optional[int] = None):
        """One plan per environment: ``(actions [B, N], state, {})``; no randomness."""
        actions, state = jax.vmap(pibt_swap.plan, in_axes=(params_axis, 0, 0))(env_params, env_states, state)
        return actions, state, {}


@dataclasses.dataclass(frozen=True, eq=False)
class GuidedPIBTPolicy:
    """PIBT on a guidance graph (:mod:`experts.guidance`): the candidates of an agent with a goal
    are ranked by the cheapest guided cost to it (``tiebreak="guided"``); priorities, tie-breaks
    and the search are PIBT's, so the joint action is conflict-free as PIBT's.

    ``distances [G, H, W]`` int32 is the guided cost table of the env's goal cells
    (:func:`experts.guidance.guided_distances` of ``env.params.goal_cells``); it is a constant of
    the compiled program (one map per program: ``params_axis`` must be None).
    """

    num_agents: int
    distances: object  # np.ndarray [G, H, W] int32
    observation_fov: Optional[int] = None
    swap: bool = False  # PIBT with swap (experts.pibt_swap) on the guided costs

    def init(self, keys: jax.Array) -> pibt.PIBTState:
        """Tie-breaks of B fresh episodes from ``keys [B]`` (PIBT's)."""
        return pibt.init_batch(keys, self.num_agents)

    def act(self, params, env_params, env_states: EnvState, obs, state: pibt.PIBTState, keys: jax.Array,
            params_axis: Optional[int] = None):
        """One guided PIBT plan per environment: ``(actions [B, N], state, {})``."""
        if params_axis is not None:
            raise ValueError("GuidedPIBTPolicy plans on one map (its guidance table): params_axis must be None")
        guided = env_params.replace(distances=jnp.asarray(self.distances))
        planner = pibt_swap.plan if self.swap else pibt.plan
        plan = lambda s, e: planner(guided, s, e, tiebreak=pibt.GUIDED)
        actions, state = jax.vmap(plan)(env_states, state)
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
    goals: jax.Array  # [B, N] int32 the goal-set ids the plan leads to (-1 before the first plan)


@dataclasses.dataclass(frozen=True)
class LaCAMPolicy:
    """LaCAM (:mod:`experts.lacam`) as a policy: plan to the current goals, follow the plan.

    * One-shot ``mapf`` (``replan_every=0``): one search at the first step (the whole episode's
      plan; its makespan must fit the episode to succeed), then each step executes the plan's
      next move; once the plan is done every agent stays on its goal.
    * Lifelong ``lmapf`` (``replan_every=k > 0``): a search to the agents' *current* goals at the
      first step and again after k executed steps (or when the plan ends sooner; after a search
      that found no plan, at the next of those k-step replans, not at every step); in between
      it executes the plan's moves. Only the environments that need a plan are searched (the
      others start the batched search on their goals, so it lasts as long as the needed ones).
      An agent that reached its goal gets its next goal from the env but keeps following the
      plan (it waits on or moves past its old goal) until the replan. Measured on the POGEMA
      mazes (``benchmarks/pogema_suite.py --tasks lmapf``) this is below PIBT's throughput.
    * Where no plan was found within the budget (``BUDGET``), or the executed plan is done, or
      the state is not the plan's (never, since plans are conflict-free and the env executes
      them exactly under both collision rules), the step falls back to PIBT
      (:func:`experts.pibt.plan`), which is conflict-free as well. A plan found but longer than
      ``config.max_length`` (``TOO_LONG``) is followed for its first ``max_length`` steps.
    * ``replan_off_plan=True`` (for expert labels on states another policy visits, e.g. BC in
      training): it also replans whenever the configuration is not the plan's configuration
      of this step (the visiting policy left the plan) or some agent's goal is not the plan's
      (lifelong: a new goal), so each action is the first move of a LaCAM plan from the
      current configuration to the current goals. After a search that found no plan it waits
      for the periodic replan (``replan_every``, if > 0); meanwhile the action is PIBT's.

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
    replan_off_plan: bool = False

    def init(self, keys: jax.Array) -> LaCAMPlanState:
        """No plan yet (``start = -1``) and the PIBT fallback's tie-breaks from ``keys [B]``."""
        b, n, t = keys.shape[0], self.num_agents, self.config.max_length
        return LaCAMPlanState(paths=jnp.zeros((b, t + 1, n, 2), jnp.int32), start=jnp.full((b,), -1, jnp.int32),
                              length=jnp.zeros((b,), jnp.int32), status=jnp.zeros((b,), jnp.int32),
                              expert=pibt.init_batch(keys, n),
                              goals=jnp.full((b, n), -1, jnp.int32))

    def with_plans(self, state: LaCAMPlanState, result: lacam.LaCAMResult, time: jax.Array,
                   goals: Optional[jax.Array] = None) -> LaCAMPlanState:
        """``state`` holding the plans ``result [B]`` (from :func:`experts.lacam.solve`, vmapped),
        whose ``paths[0]`` is the configuration at env time ``time [B]``, leading to the goal-set
        ids ``goals [B, N]`` (kept for ``replan_off_plan``; None leaves the state's)."""
        usable = (result.status == lacam.SOLVED) | (result.status == lacam.TOO_LONG)
        length = jnp.where(usable, jnp.minimum(result.length, self.config.max_length), 0)
        return state.replace(paths=result.paths, start=jnp.asarray(time, jnp.int32), length=length.astype(jnp.int32),
                             status=result.status,
                             goals=state.goals if goals is None else jnp.asarray(goals, jnp.int32))

    def act(self, params, env_params, env_states: EnvState, obs, state: LaCAMPlanState, keys: jax.Array,
            params_axis: Optional[int] = None):
        """``(actions [B, N], state, {"lacam_status": [B] int32})``: the plan's move, else PIBT's."""
        t = env_states.time
        last = state.paths.shape[1] - 1

        def plan_cells(s):  # [B, N, 2] the plan's configuration at this step
            return jnp.take_along_axis(s.paths, jnp.clip(t - s.start, 0, last)[:, None, None, None], axis=1)[:, 0]

        if self.planning:
            elapsed = t - state.start
            need = state.start < 0
            if self.replan_every > 0:  # a failed search (length 0) waits for the periodic replan
                need = need | (elapsed >= self.replan_every) | ((elapsed >= state.length) & (state.length > 0))
            if self.replan_off_plan:
                on_plan = (elapsed <= state.length) & jnp.all(plan_cells(state) == env_states.positions, axis=(1, 2))
                moved = ~on_plan & (state.length > 0)  # the visitor left a plan (a failed search waits)
                need = need | moved | jnp.any(state.goals != env_states.goals, axis=1)

            def replan(s):
                # Environments that keep their plan search from their goal configuration instead
                # (solved at once), so the batched search lasts as long as the needed searches.
                goal_cells = (jax.vmap(lambda cells, ids: cells[ids])(env_params.goal_cells, env_states.goals)
                              if params_axis == 0 else env_params.goal_cells[env_states.goals])
                starts = jnp.where(need[:, None, None], env_states.positions, goal_cells)
                result = jax.vmap(lacam.solve, in_axes=(params_axis, 0, 0, None))(
                    env_params, starts, env_states.goals, self.config)
                fresh = self.with_plans(s, result, t, env_states.goals)
                return jax.tree.map(lambda a, b: jnp.where(need.reshape(need.shape + (1,) * (a.ndim - 1)), a, b), fresh, s)

            state = jax.lax.cond(jnp.any(need), replan, lambda s: s, state)
        step = t - state.start
        here = plan_cells(state)
        follow = (state.start >= 0) & (step < state.length) & jnp.all(here == env_states.positions, axis=(1, 2))
        planned = jax.vmap(lacam.plan_actions)(state.paths, step)
        fallback, _ = jax.vmap(pibt.plan, in_axes=(params_axis, 0, 0))(env_params, env_states, state.expert)
        actions = jnp.where(follow[:, None], planned, fallback)
        return actions, state, {"lacam_status": state.status}
