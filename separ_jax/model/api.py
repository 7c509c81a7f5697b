"""The model's public API: :class:`SeparModel`, pure functions of ``(params, inputs)``.

Typical use (rollout step, then PPO / BC update)::

    model = SeparModel(make_config("tiny", fov=11))
    params = model.init(jax.random.PRNGKey(0))
    carry = model.initial_carry(B, N)
    act = jax.jit(model.act, static_argnames="greedy")
    out = act(params, obs, carry, reset, agent_mask, order, key)      # ActOutput, agent layout
    ev = model.evaluate(params, obs, carry, reset, agent_mask, order, out.actions)
    # ev.log_probs == out.log_probs (to 1e-5): the training pass reproduces the behaviour policy

Shapes: ``obs [B, N, NUM_CHANNELS, m, m]`` (float32, bfloat16 or uint8; cast to float32 inside),
``reset, agent_mask [B, N]`` bool (``reset[b, i]``: agent i's LSTM carry is zeroed before this
step, a new episode), ``order [B, N]`` int32 permutation (position -> agent), ``actions [B, N]``
int32 in 0..4, ``carry`` the :class:`LSTMCarry` of the previous call. Every per-agent output is
in **agent-index layout** (``x[b, i]`` is agent i's), whatever the order; padded agents
(``agent_mask`` False) get NOOP, log-prob 0, entropy 0 and value 0, and change nothing for the
real agents. For PPO, store the carry that went *into* each rollout and replay it with
:meth:`SeparModel.evaluate_sequence`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import lax

from separ_jax.model.config import ModelConfig
from separ_jax.model.decoding import (
    decode_cached,
    decode_full_recompute,
    decode_jacobi,
    decode_teacher_forced,
)
from separ_jax.model.geometry import Geometry
from separ_jax.model.network import SeparNetwork
from separ_jax.model.order import index_order
from separ_jax.model.types import (
    ActOutput,
    DecodeOutput,
    EncodeOutput,
    EvalOutput,
    FeatureOutput,
    LSTMCarry,
)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _init(model: "SeparModel", key: jax.Array, num_agents: int) -> dict:
    # Jitted: eager flax init dispatches (and compiles) every orthogonal QR on its own.
    cfg = model.config
    obs = jnp.zeros((1, num_agents, cfg.obs_channels, cfg.fov, cfg.fov), jnp.float32)
    mask = jnp.ones((1, num_agents), bool)
    tokens = jnp.zeros((1, num_agents), jnp.int32)
    return model.network.init(key, obs, model.initial_carry(1, num_agents), ~mask, mask, tokens)


@dataclasses.dataclass(frozen=True)
class SeparModel:
    """SePar network + decoding; hashable (by config), so usable as a jit static argument."""

    config: ModelConfig
    network: SeparNetwork = dataclasses.field(init=False, compare=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "network", SeparNetwork(self.config))

    # ----------------------------------------------------------------------------- setup
    def init(self, key: jax.Array, num_agents: int = 2) -> dict:
        """Fresh parameters ``{"params": {"features", "encoder", "decoder"}}``.

        Parameter shapes do not depend on ``num_agents`` (or the batch): one set serves every
        agent count.
        """
        return _init(self, key, num_agents)

    def initial_carry(self, batch: int, num_agents: int) -> LSTMCarry:
        """Zero LSTM carry ``[B, N, L]``."""
        zeros = jnp.zeros((batch, num_agents, self.config.lstm_dim), jnp.float32)
        return LSTMCarry(h=zeros, c=zeros)

    # ----------------------------------------------------------------- feature extractor
    def features(self, params, obs: jax.Array, carry: LSTMCarry, reset: jax.Array
                 ) -> FeatureOutput:
        """One step of the feature extractor.

        Args:
          obs: ``[B, N, NUM_CHANNELS, m, m]``; carry: ``[B, N, L]``; reset: ``[B, N]`` bool.
        Returns:
          :class:`FeatureOutput` with ``z [B, N, L]`` and the new carry.
        """
        u = self.network.apply(params, obs, method=SeparNetwork.embed)
        carry, z = self.network.apply(params, carry, u, reset, method=SeparNetwork.recur)
        return FeatureOutput(z=z, carry=carry)

    def features_sequence(self, params, obs: jax.Array, carry: LSTMCarry, reset: jax.Array
                          ) -> FeatureOutput:
        """The feature extractor over a trajectory, as a ``lax.scan`` over time.

        Args:
          obs: ``[T, B, N, NUM_CHANNELS, m, m]``; carry: ``[B, N, L]`` carry before step 0;
          reset: ``[T, B, N]`` bool (True at the first step of an episode).
        Returns:
          :class:`FeatureOutput` with ``z [T, B, N, L]`` and the carry after step T-1.
        """
        # The CNN does not depend on the carry: run it once over all T steps (one big batched
        # conv, also in the backward pass) and scan only the LSTM: per-step convs inside the
        # scan are much slower on CPU, mostly in the gradient.
        embed = lambda p, o: self.network.apply(p, o, method=SeparNetwork.embed)
        if self.config.remat:  # keep only the observations for the backward pass
            embed = jax.checkpoint(embed)
        u = embed(params, obs)  # [T, B, N, F]

        def body(c, xs):
            u_t, r = xs
            c, z = self.network.apply(params, c, u_t, r, method=SeparNetwork.recur)
            return c, z

        carry, z = lax.scan(body, carry, (u, reset))
        return FeatureOutput(z=z, carry=carry)

    # ---------------------------------------------------------------------------- encoder
    def encode(self, params, obs: jax.Array, carry: LSTMCarry, reset: jax.Array,
               agent_mask: jax.Array | None = None) -> EncodeOutput:
        """Feature extractor + MAT encoder: ``obs [B, N, NUM_CHANNELS, m, m]`` -> ô ``[B, N, d]``,
        values ``[B, N]`` and the new carry (use for bootstrap values)."""
        agent_mask = self._mask(agent_mask, obs)
        f = self.features(params, obs, carry, reset)
        rep, values = self.network.apply(params, f.z, agent_mask, method=SeparNetwork.encode)
        return EncodeOutput(obs_rep=rep, values=values, carry=f.carry)

    # ------------------------------------------------------------------------ full steps
    def act(self, params, obs: jax.Array, carry: LSTMCarry, reset: jax.Array,
            agent_mask: jax.Array | None = None, order: jax.Array | None = None,
            key: jax.Array | None = None, greedy: bool = False,
            geometry: Geometry | None = None, guess: jax.Array | None = None) -> ActOutput:
        """Choose a joint action: encode, then autoregressive decoding in ``order`` (the
        config's ``decoding``: cached scan or Jacobi passes, the same actions).

        Args:
          obs: ``[B, N, NUM_CHANNELS, m, m]``. carry: :class:`LSTMCarry` ``[B, N, L]``.
          reset: ``[B, N]`` bool. agent_mask: ``[B, N]`` bool (None = all real).
          order: ``[B, N]`` int32 permutation (None = index order).
          key: PRNG key (required unless ``greedy``). greedy: static Python bool.
          geometry: :class:`~separ_jax.model.geometry.Geometry` (``positions [B, N, 2]``, the
            map), required when the config has ``bind`` or ``shield``.
          guess: ``[B, N]`` actions to start Jacobi decoding from (e.g. the expert's plan);
            changes only its cost, never the result; ignored by the scan.
        Returns:
          :class:`ActOutput` (agent layout).
        """
        if key is None and not greedy:
            raise ValueError("act: a PRNG key is required for sampling (or pass greedy=True)")
        agent_mask = self._mask(agent_mask, obs)
        order = self._order(order, obs)
        enc = self.encode(params, obs, carry, reset, agent_mask)
        dec = self.decode(params, enc.obs_rep, agent_mask, order, key, greedy, geometry, guess)
        return ActOutput(actions=dec.actions, log_probs=dec.log_probs, entropy=dec.entropy,
                         values=enc.values, carry=enc.carry)

    def evaluate(self, params, obs: jax.Array, carry: LSTMCarry, reset: jax.Array,
                 agent_mask: jax.Array | None, order: jax.Array | None, actions: jax.Array,
                 geometry: Geometry | None = None) -> EvalOutput:
        """Teacher-forced pass: log-probs, entropies and values of given actions in a given order.

        Args as :meth:`act`, plus ``actions [B, N]`` int32 (agent layout) decoded in ``order``.
        Returns:
          :class:`EvalOutput` (agent layout) — the training pass of PPO and BC.
        """
        agent_mask = self._mask(agent_mask, obs)
        order = self._order(order, obs)
        enc = self.encode(params, obs, carry, reset, agent_mask)
        dec = decode_teacher_forced(self.network, params, enc.obs_rep, agent_mask, order, actions,
                                    geometry)
        return EvalOutput(log_probs=dec.log_probs, entropy=dec.entropy, values=enc.values,
                          logits=dec.logits, carry=enc.carry)

    def evaluate_sequence(self, params, obs: jax.Array, carry: LSTMCarry, reset: jax.Array,
                          agent_mask: jax.Array | None, order: jax.Array | None,
                          actions: jax.Array, geometry: Geometry | None = None) -> EvalOutput:
        """:meth:`evaluate` over a trajectory, replaying the LSTM from the stored start carry.

        Args:
          obs: ``[T, B, N, NUM_CHANNELS, m, m]``; carry: ``[B, N, L]`` carry before step 0;
          reset: ``[T, B, N]``; agent_mask: ``[T, B, N]``, ``[B, N]`` or None;
          order: ``[T, B, N]`` or None; actions: ``[T, B, N]``;
          geometry: positions ``[T, B, N, 2]`` and the map ``[H, W]`` or ``[B, H, W]``
            (``bind`` / ``shield``).
        Returns:
          :class:`EvalOutput` with ``[T, B, N(, A)]`` fields and the carry after step T-1.
        """
        return self.evaluate_sequence_many(params, obs, carry, reset, agent_mask, order, (actions,),
                                           geometry)[0]

    def evaluate_sequence_many(self, params, obs: jax.Array, carry: LSTMCarry, reset: jax.Array,
                               agent_mask: jax.Array | None, order: jax.Array | None,
                               action_sets: tuple, geometry: Geometry | None = None
                               ) -> tuple[EvalOutput, ...]:
        """:meth:`evaluate_sequence` for several joint actions of the same trajectory at once.

        The feature extractor and the encoder run once; the teacher-forced decoder runs once per
        entry of ``action_sets`` (each ``[T, B, N]``, e.g. the executed actions for PPO and the
        expert's labels for behaviour cloning). Returns one :class:`EvalOutput` per entry (the
        values and carry are the same in all).
        """
        t, b, n = obs.shape[:3]
        f = self.features_sequence(params, obs, carry, reset)
        mask = jnp.ones((t, b, n), bool) if agent_mask is None else jnp.broadcast_to(
            agent_mask, (t, b, n))
        order = (index_order(t * b, n) if order is None else order.reshape(t * b, n))
        flat = lambda x: x.reshape((t * b, *x.shape[2:]))
        mask_f = flat(mask)
        rep, values = self.network.apply(params, flat(f.z), mask_f, method=SeparNetwork.encode)
        unflat = lambda x: x.reshape((t, b, *x.shape[1:]))
        geo_f = None
        if geometry is not None:
            obstacles = geometry.obstacles
            if obstacles.ndim == 3:  # one map per environment: the same for every step
                obstacles = flat(jnp.broadcast_to(obstacles, (t, *obstacles.shape)))
            geo_f = Geometry(positions=flat(geometry.positions), obstacles=obstacles)
        outs = []
        for actions in action_sets:  # a static handful of action sets, not agents
            dec = decode_teacher_forced(self.network, params, rep, mask_f, order, flat(actions),
                                        geo_f)
            outs.append(EvalOutput(log_probs=unflat(dec.log_probs), entropy=unflat(dec.entropy),
                                   values=unflat(values), logits=unflat(dec.logits), carry=f.carry))
        return tuple(outs)

    # ------------------------------------------------------------------- decoder only
    def decode(self, params, obs_rep: jax.Array, agent_mask: jax.Array, order: jax.Array,
               key: jax.Array | None, greedy: bool = False, geometry: Geometry | None = None,
               guess: jax.Array | None = None) -> DecodeOutput:
        """Autoregressive decoding from ô ``[B, N, d]``: :func:`decode_cached` or, with
        ``config.decoding == "jacobi"``, :func:`decode_jacobi` started from ``guess``."""
        if self.config.decoding == "jacobi":
            return decode_jacobi(self.network, params, obs_rep, agent_mask, order, key, greedy,
                                 geometry, guess)[0]
        return decode_cached(self.network, params, obs_rep, agent_mask, order, key, greedy,
                             geometry)

    def decode_teacher_forced(self, params, obs_rep: jax.Array, agent_mask: jax.Array,
                              order: jax.Array, actions: jax.Array,
                              geometry: Geometry | None = None) -> DecodeOutput:
        """Teacher-forced decoder pass from ô (see :func:`decode_teacher_forced`)."""
        return decode_teacher_forced(self.network, params, obs_rep, agent_mask, order, actions,
                                     geometry)

    def decode_full_recompute(self, params, obs_rep: jax.Array, agent_mask: jax.Array,
                              order: jax.Array, key: jax.Array | None, greedy: bool = False,
                              geometry: Geometry | None = None) -> DecodeOutput:
        """BASELINE full-recompute decoding (benchmarks only; see :func:`decode_full_recompute`)."""
        return decode_full_recompute(self.network, params, obs_rep, agent_mask, order, key,
                                     greedy, geometry)

    # ---------------------------------------------------------------------------- helpers
    @staticmethod
    def _mask(agent_mask, obs) -> jax.Array:
        b, n = obs.shape[:2]
        return jnp.ones((b, n), bool) if agent_mask is None else agent_mask.astype(bool)

    @staticmethod
    def _order(order, obs) -> jax.Array:
        b, n = obs.shape[:2]
        return index_order(b, n) if order is None else order.astype(jnp.int32)
