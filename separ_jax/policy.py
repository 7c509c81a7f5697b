"""The SePar network as a policy of the rollout engine (:mod:`env.rollout`), and
:class:`Labelled`, which adds a teacher's labels to any such policy for behaviour cloning::

    policy = SeparPolicy(model, num_agents=8, observation_fov=11, order="commit", mode="greedy")
    labelled = Labelled(SeparPolicy(model, 8, 11, mode="sample"), make_teacher("pibt_swap", env))

``mode``: ``sample`` (the behaviour policy: actions sampled with the step's key; log-probs and
values in ``extras``), ``greedy`` (argmax at every decoding position) or ``expert`` (the
teacher's actions are executed and the network only advances its LSTM carry, so a BC update can
replay the features on teacher-visited states; needs :class:`Labelled`).

With ``model.config.bind`` or ``shield`` the network also reads the agents' cells and the map
(:func:`geometry_of`); ``order="commit"`` decodes in the order in which PIBT fixes the agents'
moves on each state (:func:`experts.pibt.plan_with_order`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
from flax import struct

from env.types import EnvState
from experts import pibt
from separ_jax.config import ORDERS
from separ_jax.model.api import SeparModel
from separ_jax.model.geometry import Geometry
from separ_jax.model.types import LSTMCarry

MODES = ("sample", "greedy", "expert")


@struct.dataclass
class SeparState:
    """Per-environment state of :class:`SeparPolicy` (leading ``[B]`` axis). The field order is
    that of the training checkpoints' leaves."""

    expert: pibt.PIBTState  # [B, N] tie-breaks of the episode
    carry: LSTMCarry  # [B, N, L] LSTM carry before the next observation
    reset: jax.Array  # [B, N] bool: the next observation starts an episode


def decoding_order(mode: str, key: jax.Array, env_params, env_states: EnvState, expert_states: pibt.PIBTState,
                   params_axis: Optional[int] = None, commit_order: Optional[jax.Array] = None) -> jax.Array:
    """``[B, N]`` int32 decoding orders (position -> agent) for a batch of environments.

    ``mode`` (static): ``index`` (0..N-1), ``random`` (a fresh permutation per environment
    from ``key``), ``priority`` (the PIBT expert's priority order of each state) or ``commit``
    (``commit_order``: the order in which PIBT fixed each agent's move, from
    :func:`experts.pibt.plan_with_order`).
    """
    b, n = env_states.positions.shape[:2]
    if mode == "commit":
        if commit_order is None:
            raise ValueError("the commit order comes from PIBT's plan: pass commit_order")
        return commit_order.astype(jnp.int32)
    if mode == "random":
        return jax.vmap(lambda k: jax.random.permutation(k, n))(jax.random.split(key, b)).astype(jnp.int32)
    if mode == "priority":
        return jax.vmap(pibt.priority_order, in_axes=(params_axis, 0, 0))(env_params, env_states, expert_states).astype(jnp.int32)
    return jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (b, n))


def geometry_of(env_params, env_states: EnvState, params_axis: Optional[int] = None) -> Geometry:
    """The decoder's grid input for a batch: ``positions [B, N, 2]`` and the map ``[H, W]``
    (one map) or ``[B, H, W]`` (``params_axis == 0``: one map per environment)."""
    return Geometry(positions=env_states.positions, obstacles=env_params.obstacles)


@dataclasses.dataclass(frozen=True)
class SeparPolicy:
    """SePar (encoder + autoregressive decoding) acting on the ``NUM_CHANNELS``-plane observation (:mod:`env.observation`).

    Attributes:
      model: the :class:`SeparModel` (its parameters come in as ``params``).
      num_agents: N.
      observation_fov: m of the observation it reads.
      order: decoding order ``index`` | ``random`` | ``priority`` | ``commit`` (see
        :func:`decoding_order`; ``commit`` plans with PIBT on every state unless the caller
        passes PIBT's commit order).
      mode: ``sample`` | ``greedy`` | ``expert`` (see the module docstring).
    """

    model: SeparModel
    num_agents: int
    observation_fov: int
    order: str = "index"
    mode: str = "sample"

    def __post_init__(self):
        if self.order not in ORDERS:
            raise ValueError(f"order {self.order!r} is not one of {', '.join(ORDERS)}")
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} is not one of {', '.join(MODES)}")

    def init(self, keys: jax.Array) -> SeparState:
        """State of B fresh episodes from ``keys [B]`` (the keys draw PIBT's tie-breaks)."""
        b, n = keys.shape[0], self.num_agents
        return SeparState(expert=pibt.init_batch(keys, n),
                          carry=self.model.initial_carry(b, n), reset=jnp.ones((b, n), bool))

    def act(self, params, env_params, env_states: EnvState, obs: jax.Array, state: SeparState, keys: jax.Array,
            params_axis: Optional[int] = None, teacher_actions: Optional[jax.Array] = None,
            commit_order: Optional[jax.Array] = None):
        """``(actions [B, N], state, extras)``.

        ``keys``: the step's two policy keys (decoding order, action sampling).
        ``teacher_actions [B, N]``: a teacher's labels of this state (:class:`Labelled`): the
        actions of ``expert`` mode and the starting guess of Jacobi decoding (which changes only
        the number of passes, never the actions). ``commit_order [B, N]``: PIBT's commit order
        of this state, when the caller has it (``order="commit"`` then plans no PIBT of its
        own). ``extras``: ``order [B, N]``, ``log_probs [B, N]`` and ``values [B, N]`` (zeros
        in ``expert`` mode) and ``reset [B, N]`` (the flags this observation was taken with).
        """
        k_order, k_act = keys[0], keys[1]
        b, n = obs.shape[:2]
        guess = teacher_actions
        if self.order == "commit" and commit_order is None:
            planned, commit_order, _ = jax.vmap(pibt.plan_with_order, in_axes=(params_axis, 0, 0))(
                env_params, env_states, state.expert)
            guess = planned if guess is None else guess
        order = decoding_order(self.order, k_order, env_params, env_states, state.expert, params_axis, commit_order)
        geometry = geometry_of(env_params, env_states, params_axis) if self.model.config.uses_geometry else None
        if self.mode == "expert":
            if teacher_actions is None:
                raise ValueError("mode 'expert' executes a teacher's actions: wrap the policy in Labelled")
            feats = self.model.features(params, obs, state.carry, state.reset)
            actions, carry = teacher_actions, feats.carry
            log_probs = values = jnp.zeros((b, n), jnp.float32)
        else:
            greedy = self.mode == "greedy"
            out = self.model.act(params, obs, state.carry, state.reset, None, order, None if greedy else k_act,
                                 greedy=greedy, geometry=geometry, guess=guess)
            actions, log_probs, values, carry = out.actions, out.log_probs, out.values, out.carry
        extras = {"order": order, "log_probs": log_probs, "values": values, "reset": state.reset}
        new_state = SeparState(expert=state.expert, carry=carry, reset=jnp.zeros((b, n), bool))
        return actions, new_state, extras

    def bootstrap_values(self, params, obs: jax.Array, state: SeparState) -> jax.Array:
        """``[B, N]`` values of the states observed as ``obs``, continuing the episode's carry
        (the true final state of a truncated episode)."""
        b, n = obs.shape[:2]
        return self.model.encode(params, obs, state.carry, jnp.zeros((b, n), bool)).values


@struct.dataclass
class LabelledState:
    """Per-environment state of :class:`Labelled` (leading ``[B]`` axis)."""

    inner: Any  # the labelled policy's state (SeparState)
    teacher: Any  # the teacher's state (e.g. PIBT's tie-breaks, LaCAM's current plans)


@dataclasses.dataclass(frozen=True)
class Labelled:
    """``inner`` with a teacher's labels of every state it visits (``extras["expert_actions"]
    [B, N]``, the DAgger labels of behaviour cloning).

    ``teacher`` is any planner policy (:func:`experts.registry.make_teacher`); it acts on the
    visited states with its own per-episode state, and its actions are the labels. ``inner``
    takes them as ``teacher_actions`` (executed in ``expert`` mode) and, where the teacher
    returns PIBT's commit order (``extras["commit_order"]``), decodes in it without planning
    again. Everything else (decoding order, log-probs, values, the LSTM carry) is the inner
    policy's.
    """

    inner: SeparPolicy
    teacher: Any

    @property
    def observation_fov(self) -> Optional[int]:
        return self.inner.observation_fov

    @property
    def num_agents(self) -> int:
        return self.inner.num_agents

    def init(self, keys: jax.Array) -> LabelledState:
        """Both states of B fresh episodes from the same ``keys [B]``."""
        return LabelledState(inner=self.inner.init(keys), teacher=self.teacher.init(keys))

    def act(self, params, env_params, env_states: EnvState, obs: jax.Array, state: LabelledState, keys: jax.Array,
            params_axis: Optional[int] = None):
        """``(actions [B, N], state, extras)``: the inner policy's, with ``expert_actions``."""
        labels, teacher_state, teacher_extras = self.teacher.act(None, env_params, env_states, None, state.teacher,
                                                                 keys, params_axis)
        actions, inner_state, extras = self.inner.act(params, env_params, env_states, obs, state.inner, keys,
                                                      params_axis, teacher_actions=labels,
                                                      commit_order=teacher_extras.get("commit_order"))
        return actions, LabelledState(inner=inner_state, teacher=teacher_state), {**extras, "expert_actions": labels}

    def bootstrap_values(self, params, obs: jax.Array, state: LabelledState) -> jax.Array:
        """The inner policy's :meth:`SeparPolicy.bootstrap_values`."""
        return self.inner.bootstrap_values(params, obs, state.inner)
