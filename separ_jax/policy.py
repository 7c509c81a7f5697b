"""The SePar network as a policy of the rollout engine (:mod:`env.rollout`).

One class serves training and evaluation::

    policy = SeparPolicy(model, num_agents=8, observation_fov=11, order="index", mode="sample", labels=True)

``mode``: ``sample`` (the behaviour policy: actions sampled with the step's key; log-probs and
values in ``extras``), ``greedy`` (argmax at every decoding position) or ``expert`` (the PIBT
expert drives, the network only advances its LSTM carry, so a BC update can replay the
features on expert-visited states). ``labels=True`` also computes PIBT's joint action on every
visited state (``extras["expert_actions"]``, the DAgger labels of behaviour cloning); the
``expert`` mode needs them.

With ``model.config.bind`` or ``shield`` the network also reads the agents' cells and the map
(:func:`geometry_of`); ``order="commit"`` runs PIBT on every state to decode in PIBT's commit
order (:func:`experts.pibt.plan_with_order`).

State (:class:`SeparState`, every leaf ``[B, ...]``): the PIBT tie-breaks of the episode (the
expert's and the ``priority`` order's), the LSTM carry and the flags "the next observation
starts an episode". Its fields are laid out in the order of the training state before the
rollout engine existed, so checkpoints written then still load.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from env.types import EnvState
from experts import pibt, pibt_swap
from separ_jax.config import ORDERS
from separ_jax.model.api import SeparModel
from separ_jax.model.geometry import Geometry
from separ_jax.model.types import LSTMCarry

MODES = ("sample", "greedy", "expert")


@struct.dataclass
class SeparState:
    """Per-environment state of :class:`SeparPolicy` (leading ``[B]`` axis)."""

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
    """SePar (encoder + cached autoregressive decoding) acting on the 13-plane observation.

    Attributes:
      model: the :class:`SeparModel` (its parameters come in as ``params``).
      num_agents: N.
      observation_fov: m of the observation it reads.
      order: decoding order ``index`` | ``random`` | ``priority`` | ``commit`` (see
        :func:`decoding_order`; ``commit`` runs PIBT on every state, labels or not).
      mode: ``sample`` | ``greedy`` | ``expert`` (see the module docstring).
      labels: compute the expert's action on every state (``extras["expert_actions"]``).
      expert: whose actions the labels are: ``pibt`` (:mod:`experts.pibt`) or ``pibt_swap``
        (PIBT with swap, :mod:`experts.pibt_swap`; ``loss.expert = pibt_swap``). The decoding
        order ``commit`` stays plain PIBT's either way; Jacobi decoding starts from the labels.
    """

    model: SeparModel
    num_agents: int
    observation_fov: int
    order: str = "index"
    mode: str = "sample"
    labels: bool = False
    expert: str = "pibt"

    def __post_init__(self):
        if self.order not in ORDERS:
            raise ValueError(f"order {self.order!r} is not one of {', '.join(ORDERS)}")
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} is not one of {', '.join(MODES)}")
        if self.expert not in ("pibt", "pibt_swap"):
            raise ValueError(f"expert {self.expert!r} is not one of pibt, pibt_swap")
        if self.mode == "expert" and not self.labels:
            raise ValueError("mode 'expert' acts with the expert's labels: set labels=True")

    def init(self, keys: jax.Array) -> SeparState:
        """State of B fresh episodes from ``keys [B]`` (the keys draw PIBT's tie-breaks)."""
        b, n = keys.shape[0], self.num_agents
        return SeparState(expert=jax.vmap(pibt.init, in_axes=(0, None))(keys, n),
                          carry=self.model.initial_carry(b, n), reset=jnp.ones((b, n), bool))

    def act(self, params, env_params, env_states: EnvState, obs: jax.Array, state: SeparState, keys: jax.Array,
            params_axis: Optional[int] = None):
        """``(actions [B, N], state, extras)``.

        ``keys``: the step's two policy keys (decoding order, action sampling). ``extras``:
        ``order [B, N]``, ``log_probs [B, N]`` and ``values [B, N]`` (zeros in ``expert``
        mode), ``reset [B, N]`` (the flags this observation was taken with) and, with
        ``labels``, ``expert_actions [B, N]``.
        """
        k_order, k_act = keys[0], keys[1]
        b, n = obs.shape[:2]
        expert_state, labels, commit = state.expert, None, None
        if self.order == "commit":
            labels, commit, expert_state = jax.vmap(pibt.plan_with_order, in_axes=(params_axis, 0, 0))(
                env_params, env_states, state.expert)
        elif self.labels:
            labels, expert_state = jax.vmap(pibt.plan, in_axes=(params_axis, 0, 0))(env_params, env_states, state.expert)
        if self.labels and self.expert == "pibt_swap":
            labels, _ = jax.vmap(pibt_swap.plan, in_axes=(params_axis, 0, 0))(env_params, env_states, state.expert)
        order = decoding_order(self.order, k_order, env_params, env_states, state.expert, params_axis, commit)
        geometry = geometry_of(env_params, env_states, params_axis) if self.model.config.uses_geometry else None
        if self.mode == "expert":
            feats = self.model.features(params, obs, state.carry, state.reset)
            actions, carry = labels, feats.carry
            log_probs = values = jnp.zeros((b, n), jnp.float32)
        else:
            greedy = self.mode == "greedy"
            # The expert's plan (when this step made one) is Jacobi decoding's starting guess: a
            # policy trained to imitate it settles in a few passes; the actions do not depend on it.
            out = self.model.act(params, obs, state.carry, state.reset, None, order, None if greedy else k_act,
                                 greedy=greedy, geometry=geometry, guess=labels)
            actions, log_probs, values, carry = out.actions, out.log_probs, out.values, out.carry
        extras = {"order": order, "log_probs": log_probs, "values": values, "reset": state.reset}
        if self.labels:
            extras["expert_actions"] = labels
        new_state = SeparState(expert=expert_state, carry=carry, reset=jnp.zeros((b, n), bool))
        return actions, new_state, extras

    def bootstrap_values(self, params, obs: jax.Array, state: SeparState) -> jax.Array:
        """``[B, N]`` values of the states observed as ``obs``, continuing the episode's carry
        (the true final state of a truncated episode)."""
        b, n = obs.shape[:2]
        return self.model.encode(params, obs, state.carry, jnp.zeros((b, n), bool)).values
