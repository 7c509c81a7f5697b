"""The one rollout engine: a policy acting in a batch of environments, as one ``lax.scan``.

Every rollout in the project — training's two streams, evaluation of the policy and of the
baselines, ``separ render``, ``separ demo``, the benchmarks — is :func:`make_rollout` with a
policy that follows the small :class:`Policy` protocol::

    policy = PIBTPolicy(env.num_agents)                       # experts.policies
    start, run_key = reset_episodes(env, policy, keys, env.params)   # keys [B]: one per instance
    run = make_rollout(env, policy, steps=256, emit=lambda s: s.info.blocked)
    final, blocked = jax.jit(run)(None, env.params, None, start, run_key)   # blocked [T, B, N]

A policy is three things (all batched over the B environments):

* ``observation_fov``: the side m of the observation window it reads, or ``None`` (then the
  engine never computes an observation, so baselines pay nothing for it);
* ``init(keys [B]) -> state``: its per-environment state of fresh episodes (``()`` if none);
* ``act(params, env_params, env_states, obs, state, keys, params_axis) -> (actions [B, N],
  state, extras)``: ``params`` are its own (network weights, or ``None``), ``obs`` is
  ``[B, N, NUM_CHANNELS, m, m]`` or ``None``, ``keys`` the step's two policy keys (see below), and
  ``extras`` a dict of per-step arrays (log-probs, values, decoding order, expert labels...)
  that the engine hands to ``emit``.

A policy may also define ``bootstrap_values(params, obs, state) -> [B, N]``: with
``make_rollout(..., bootstrap=True)`` the engine then computes, on the steps where some episode
hit the time limit, the value of the true final state (``StepRecord.final_values``), which
learners need to bootstrap through truncation.

**Instances and keys — the one convention.** Which instance an environment plays is decided
by two keys: one for ``env.reset`` (starts, goals, the order stream) and one for
``policy.init`` (e.g. PIBT's tie-breaks). :func:`reset_batch` is the only function that
resets a batch; both derivations of its keys live here:

* :func:`reset_episodes` (evaluation): one key per instance; instance ``i``'s key splits into
  ``(env key, policy key, run key)``; the run is driven by the first instance's run key.
  Every evaluation (policy, expert, random) goes through it, so "the same instances" holds by
  construction for any two policies given the same keys;
* :func:`reset_streams` (training streams and auto-reset): one key for the whole batch, split
  into an env key and a policy key, each split over the B environments.

Each step's key splits into four: the policy's two keys (a sequential policy draws its decoding
order from the first and samples its actions with the second), the key of ``env.step`` (split
over the environments) and the key of the auto-reset. Step ``t``'s key is
``jax.random.fold_in(key, t)``, computed inside the scan from the step index, where ``t``
counts from ``run``'s ``first_step`` (default 0). With jax's default
``jax_threefry_partitionable=True`` this is bit-identical to ``jax.random.split(key, T)[t]``
(the keys the engine used before), so every earlier result is unchanged; and because step
``t``'s key depends on ``t`` alone, not on T, a long rollout run as consecutive chunks
(``first_step = 0, C, 2C, ...``) plays exactly the steps of one long scan.

``emit`` chooses what is stacked over time (``[T, ...]``): a function of the step's
:class:`StepRecord`, or ``None`` for nothing. Fields ``emit`` does not read cost nothing: XLA
drops them.

**Long evaluations stream.** :func:`make_evaluation` runs an episode of T steps as a host loop
over jitted chunks of at most ``chunk`` steps (one compiled program for the chunk length, at
most one more for the remainder), carrying the rollout state and each episode's ``done_step``
from chunk to chunk; without ``emit`` its memory is that of one chunk, whatever T (a
20,000-step episode, or 10^7 steps, runs in the memory of 1,024). With ``emit`` the emitted
values are stacked over all T steps, so that memory grows with T.

With ``auto_reset=True`` environments whose episode ended start a fresh instance
(:func:`reset_streams` on the step's reset key), and their policy state is replaced by the fresh
one; ``StepRecord.next_state`` still holds the true final state. With ``params_axis=0`` the
env params and the observation tables carry a leading ``[B]`` axis (one same-shaped map per
environment, see :mod:`experts.batching`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from env.environment import Environment
from env.observation import observe_batch
from env.types import EnvState, StepInfo


class Policy(Protocol):
    """What :func:`make_rollout` needs of a policy (see the module docstring)."""

    observation_fov: Optional[int]

    def init(self, keys: jax.Array) -> Any:
        """Policy state of B fresh episodes from ``keys [B]``."""

    def act(self, params, env_params, env_states: EnvState, obs: Optional[jax.Array], state, keys: jax.Array,
            params_axis: Optional[int] = None) -> tuple[jax.Array, Any, dict]:
        """``(actions [B, N] int32, new state, extras)`` for B environments."""


@struct.dataclass
class RolloutState:
    """What a rollout carries from step to step (every leaf has a leading ``[B]`` axis)."""

    env: EnvState  # [B] environment states
    policy: Any  # [B] policy states


@struct.dataclass
class StepRecord:
    """One step of B environments, as ``emit`` sees it (before stacking)."""

    state: EnvState  # [B] states the policy acted in
    policy_state: Any  # [B] policy states before the step
    obs: Optional[jax.Array]  # [B, N, NUM_CHANNELS, m, m] the observation acted on, or None
    actions: jax.Array  # [B, N] int32 joint actions
    rewards: jax.Array  # [B, N] float32
    done: jax.Array  # [B] bool episode ended with this step (terminated | truncated)
    info: StepInfo  # [B] per-agent events of the step
    next_state: EnvState  # [B] states after the step, before any auto-reset (true final states)
    extras: dict  # the policy's per-step outputs
    final_values: Optional[jax.Array]  # [B, N] V(next_state) where truncated, else 0; None if not computed


def where_tree(mask: jax.Array, a, b):
    """Per-environment select of two batched pytrees: ``a`` where ``mask [B]``, else ``b``."""

    def select(x, y):
        m = mask.reshape(mask.shape + (1,) * (x.ndim - 1))
        return jnp.where(m, x, y)

    return jax.tree.map(select, a, b)


def reset_batch(env: Environment, policy: Policy, env_keys: jax.Array, policy_keys: jax.Array,
                env_params, params_axis: Optional[int] = None) -> RolloutState:
    """Fresh instances: ``env.reset`` on ``env_keys [B]`` and ``policy.init`` on ``policy_keys [B]``.

    The only function that resets a batch; see the module docstring for the two ways its keys
    are derived.
    """
    states = jax.vmap(env.reset, in_axes=(0, params_axis))(env_keys, env_params)
    return RolloutState(env=states, policy=policy.init(policy_keys))


def reset_streams(env: Environment, policy: Policy, key: jax.Array, batch: int, env_params,
                  params_axis: Optional[int] = None) -> RolloutState:
    """``batch`` fresh instances from one key (training streams, auto-reset)."""
    k_env, k_policy = jax.random.split(key)
    return reset_batch(env, policy, jax.random.split(k_env, batch), jax.random.split(k_policy, batch),
                       env_params, params_axis)


def reset_episodes(env: Environment, policy: Policy, keys: jax.Array, env_params,
                   params_axis: Optional[int] = None) -> tuple[RolloutState, jax.Array]:
    """Evaluation instances, one per key of ``keys [B]``: ``(start, run key)``.

    Instance ``i`` depends on ``keys[i]`` alone (not on B), and two policies given the same keys
    face the same instances (same starts, goals and order streams).
    """
    parts = jax.vmap(lambda k: jax.random.split(k, 3))(keys)  # [B, 3, ...]
    start = reset_batch(env, policy, parts[:, 0], parts[:, 1], env_params, params_axis)
    return start, parts[0, 2]


def make_rollout(env: Environment, policy: Policy, steps: int, *, auto_reset: bool = False,
                 emit: Optional[Callable[[StepRecord], Any]] = None, params_axis: Optional[int] = None,
                 bootstrap: bool = False):
    """A pure ``run(params, env_params, tables, start, key) -> (final, emitted)``.

    Args:
      env: the environment (static config; its constants come in as ``env_params``).
      policy: a :class:`Policy`.
      steps: T, steps per call (static).
      auto_reset: start a fresh instance where an episode ended (training); off for evaluation,
        which rolls out exactly one episode and reads the final states.
      emit: ``StepRecord -> pytree`` stacked to ``[T, ...]``; ``None`` stacks nothing.
      params_axis: ``None`` (one map for the batch) or 0 (``env_params`` and ``tables`` batched).
      bootstrap: fill ``StepRecord.final_values`` with the policy's ``bootstrap_values``.
    Returns:
      ``run(params, env_params, tables, start: RolloutState, key, first_step=0) ->
      (RolloutState, emitted)`` where ``params`` are the policy's, ``tables`` the
      :func:`env.observation.make_observation_tables` of the map (``None`` when the policy reads
      no observation), ``key`` drives the steps and ``first_step`` (int, may be traced) is the
      index of the first of the T steps: step ``first_step + i`` uses
      ``jax.random.fold_in(key, first_step + i)``, so ``run(..., first_step=C)`` from the final
      state of ``run(..., first_step=0)`` continues one 2C-step rollout exactly. Jit it, or call
      it inside a jitted program.
    """
    fov = policy.observation_fov
    if bootstrap and not hasattr(policy, "bootstrap_values"):
        raise ValueError(f"bootstrap=True but {type(policy).__name__} has no bootstrap_values")
    values_of = policy.bootstrap_values if bootstrap else None

    def run(params, env_params, tables, start: RolloutState, key: jax.Array, first_step=0):
        b = start.env.time.shape[0]
        observe = (lambda states: observe_batch(env_params, states, tables, fov, params_axis)) if fov else None
        env_step = jax.vmap(env.step, in_axes=(0, 0, 0, params_axis))

        def body(carry: RolloutState, t):
            # fold_in(key, t) == split(key, T)[t] (partitionable threefry): chunk-independent keys.
            step_key = jax.random.fold_in(key, t)
            k_order, k_act, k_step, k_reset = jax.random.split(step_key, 4)
            obs = observe(carry.env) if observe else None
            actions, policy_state, extras = policy.act(params, env_params, carry.env, obs, carry.policy,
                                                       jnp.stack([k_order, k_act]), params_axis)
            nxt, rewards, done, info = env_step(jax.random.split(k_step, b), carry.env, actions, env_params)
            final_values = None
            if values_of is not None:
                n = actions.shape[1]

                def values_at_truncation():
                    v = values_of(params, observe(nxt) if observe else None, policy_state)
                    return jnp.where(info.truncated[:, None], v, 0.0).astype(jnp.float32)

                # Only steps that truncate some episode pay for the extra encoder pass.
                final_values = jax.lax.cond(jnp.any(info.truncated), values_at_truncation,
                                            lambda: jnp.zeros((b, n), jnp.float32))
            stepped = RolloutState(env=nxt, policy=policy_state)
            following = stepped
            if auto_reset:
                def fresh():
                    new = reset_streams(env, policy, k_reset, b, env_params, params_axis)
                    return where_tree(done, new, stepped)

                # Fixed-length episodes end together: the reset runs only on those steps.
                following = jax.lax.cond(jnp.any(done), fresh, lambda: stepped)
            record = StepRecord(state=carry.env, policy_state=carry.policy, obs=obs, actions=actions, rewards=rewards,
                                done=done, info=info, next_state=nxt, extras=extras, final_values=final_values)
            return following, (emit(record) if emit is not None else None)

        # Step indices, not a [T, 2] key array: nothing of size T is materialised but the output.
        indices = jnp.asarray(first_step, jnp.int32) + jnp.arange(steps, dtype=jnp.int32)
        return jax.lax.scan(body, start, indices)

    return run


@dataclasses.dataclass(frozen=True)
class ReplayPolicy:
    """Plays a given joint-action table: its ``params`` are the actions ``[T, B, N]`` int, its
    state the step index ``[B]`` int32. For replays (a recorded or another simulator's action
    sequence) and for benchmarks of the environment itself, where the actions must be fixed
    in advance and identical across the systems compared."""

    observation_fov: Optional[int] = None

    def init(self, keys: jax.Array) -> jax.Array:
        return jnp.zeros((keys.shape[0],), jnp.int32)

    def act(self, params, env_params, env_states: EnvState, obs, state: jax.Array, keys: jax.Array,
            params_axis: Optional[int] = None):
        """``(params[state[b], b] for each b: [B, N] int32, state + 1, {})``."""
        b = state.shape[0]
        actions = params[state, jnp.arange(b)].astype(jnp.int32)
        return actions, state + 1, {}


def first_done_step(done: jax.Array) -> jax.Array:
    """``[B]`` int32: the step count after which ``done [T, B]`` first held (T if never)."""
    steps = done.shape[0]
    hit = jnp.any(done, axis=0)
    return jnp.where(hit, jnp.argmax(done, axis=0) + 1, steps).astype(jnp.int32)


DEFAULT_CHUNK = 1024


def make_evaluation(env: Environment, policy: Policy, steps: Optional[int] = None, params_axis: Optional[int] = None,
                    emit: Optional[Callable[[StepRecord], Any]] = None, chunk: int = DEFAULT_CHUNK,
                    marks: tuple[int, ...] = ()):
    """``run(params, env_params, tables, keys [B]) -> (metrics, done_step, emitted)``, streamed in chunks.

    One episode (``steps``, default the env's ``max_steps``) on each of the instances named by
    ``keys`` (:func:`reset_episodes`); ``metrics`` are :meth:`env.environment.Environment.metrics`
    of the final states (``[B]`` per name), ``done_step [B]`` int32 the step count after which
    each episode first reported ``done`` (T if never; ``mapf`` episodes may end early and then
    keep stepping with every agent on its goal), ``emitted`` the ``emit`` values stacked to
    ``[T, ...]`` (``None`` without ``emit``).

    ``run`` is a host loop, not a jittable function: it resets the batch (one jitted program),
    then runs the T steps as ``T // chunk`` calls of one jitted chunk of ``chunk`` steps and, if
    ``chunk`` does not divide T, one call of a jitted remainder (so at most two rollout programs
    are compiled, each once per ``run``; later calls reuse them), passing the step offset so the
    keys are those of one T-step scan (see the module docstring): the results equal a one-scan
    evaluation exactly. ``done_step`` is folded in chunk by chunk (a ``[B]`` carry), so without
    ``emit`` memory does not grow with T; with ``emit`` the emitted values of every step are kept
    (``T x`` their size). The chunks are dispatched asynchronously: the host does not wait
    between them.

    Args:
      env, policy: the environment and a :class:`Policy`.
      steps: T, steps of the episode (default ``env.config.max_steps``).
      params_axis: ``None`` (one map) or 0 (``env_params`` and ``tables`` batched over B).
      emit: ``StepRecord -> pytree`` kept for every step, or ``None``.
      chunk: C >= 1, the most steps one compiled program runs.
      marks: step counts t (0 < t < T) after which the metrics are also taken: ``metrics``
        then holds ``NAME@t`` beside each ``NAME`` (the chunks end at each mark, so the steps
        and their keys are those of the unmarked run; at most two more programs per mark).
    """
    steps = env.config.max_steps if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    chunk = min(int(chunk), steps)
    bounds = sorted({int(m) for m in marks if 0 < int(m) < steps}) + [steps]
    lengths, begin = [], 0
    for end in bounds:  # each segment between marks, in chunks of at most C steps
        full, rest = divmod(end - begin, chunk)
        lengths += [chunk] * full + ([rest] if rest else [])
        begin = end

    @jax.jit
    def start_of(env_params, keys):
        return reset_episodes(env, policy, keys, env_params, params_axis)

    def chunk_program(length: int):
        rollout = make_rollout(env, policy, length, emit=lambda s: (s.done, emit(s) if emit else None),
                               params_axis=params_axis)

        @jax.jit
        def run_chunk(params, env_params, tables, carry: RolloutState, run_key, first_step, done_step):
            final, (done, emitted) = rollout(params, env_params, tables, carry, run_key, first_step)
            # done [length, B] stays inside this program; only the [B] first-done step leaves it.
            hit = jnp.any(done, axis=0)
            here = (first_step + jnp.argmax(done, axis=0) + 1).astype(jnp.int32)
            done_step = jnp.where(hit & (done_step == steps), here, done_step)
            return final, done_step, emitted

        return run_chunk

    programs = {length: chunk_program(length) for length in set(lengths)}

    @jax.jit
    def metrics_of(final_env, env_params):
        return jax.vmap(env.metrics, in_axes=(0, params_axis))(final_env, env_params)

    def run(params, env_params, tables, keys):
        carry, run_key = start_of(env_params, keys)
        done_step = jnp.full((keys.shape[0],), steps, jnp.int32)  # T = "not done yet"
        pieces, at_marks = [], {}
        first = 0
        for length in lengths:
            carry, done_step, emitted = programs[length](params, env_params, tables, carry, run_key,
                                                         jnp.int32(first), done_step)
            if emit is not None:
                pieces.append(emitted)
            first += length
            if first in bounds[:-1]:
                at_marks.update({f"{k}@{first}": v for k, v in metrics_of(carry.env, env_params).items()})
        emitted = None
        if emit is not None:
            emitted = pieces[0] if len(pieces) == 1 else jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *pieces)
        return {**metrics_of(carry.env, env_params), **at_marks}, done_step, emitted

    run.chunk = chunk  # C actually used (min(chunk, T))
    run.programs = programs  # {length: jitted chunk}: without marks at most two, the chunk and the remainder
    return run
