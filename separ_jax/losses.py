"""Pure training losses: GAE, the PPO clipped surrogate, the value loss, the entropy bonus and the
behaviour-cloning cross-entropy (SPEC §6).

Every function is a pure function of arrays (no config, no model, no RNG), called inside the
trainer's jitted iteration. ``tests/test_losses.py`` pins their float32 operations and their
order bit for bit. Two things keep results reproducible to the last bit:

* pass ``gamma``, ``lam``, ``clip`` and ``huber_delta`` as **Python floats** (config values):
  products such as ``gamma * lam`` and ``1.0 - clip`` are then folded in float64 by Python and
  rounded once to float32 (jax arrays work, but those products are then float32);
* keep the ``[T, B, N]`` shapes: a reduction over a differently shaped array may sum in a
  different order.

Shape letters: ``T`` rollout steps, ``B`` environments, ``N`` agents, ``A`` actions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax import lax

NORM_EPS = 1e-8  # added to the std in normalize: equal advantages give zeros, not NaN


# --------------------------------------------------------------------------------------- GAE
def gae(rewards: jax.Array, values: jax.Array, last_values: jax.Array, terminated: jax.Array,
        truncated: jax.Array, final_values: jax.Array, gamma: float, lam: float
        ) -> tuple[jax.Array, jax.Array]:
    """Per-agent generalised advantage estimation over one rollout.

    Args:
      rewards: ``[T, B, N]`` float32 reward of agent i for step t (env reward units).
      values: ``[T, B, N]`` float32 V_i(s_t) from the rollout (same units, discounted return).
      last_values: ``[B, N]`` float32 V_i of the state after the last step (bootstrap of the
        rollout's cut, the episode goes on there).
      terminated: ``[T, B]`` bool, step t ended the episode in a true terminal state.
      truncated: ``[T, B]`` bool, step t ended the episode by the time limit.
      final_values: ``[T, B, N]`` float32 V_i of the true final state of step t where
        ``truncated`` (ignored elsewhere): after an auto-reset ``values[t + 1]`` belongs to the
        next episode, so a truncated step bootstraps from this instead.
      gamma: discount (Python float). lam: GAE lambda (Python float).
    Returns:
      ``(advantages, returns)``, both ``[T, B, N]`` float32; ``returns = advantages + values``
      (the value targets).
    """
    next_values = jnp.concatenate([values[1:], last_values[None]], axis=0)
    # Time-limit truncation is not a terminal: bootstrap with V(true final state).
    next_values = jnp.where(truncated[..., None], final_values, next_values)
    not_terminal = 1.0 - terminated[..., None].astype(jnp.float32)  # terminals do not bootstrap
    # Either end of an episode cuts the recursion: the next step belongs to another episode.
    continues = 1.0 - (terminated | truncated)[..., None].astype(jnp.float32)
    deltas = rewards + gamma * next_values * not_terminal - values

    def back(acc, xs):
        delta, cont = xs
        # ``gamma * lam`` is one Python-float product (see the module docstring).
        acc = delta + gamma * lam * cont * acc
        return acc, acc

    _, adv = lax.scan(back, jnp.zeros_like(last_values), (deltas, continues), reverse=True)
    returns = adv + values
    return adv, returns


def normalize(x: jax.Array) -> jax.Array:
    """``(x - mean(x)) / (std(x) + 1e-8)`` over all elements of ``x`` (any shape, same shape
    out; population std). Makes the surrogate's scale independent of the reward scale."""
    return (x - x.mean()) / (x.std() + NORM_EPS)


def joint_advantage(advantages: jax.Array) -> jax.Array:
    """The joint (team) advantage ``[T, B]`` from per-agent advantages ``[T, B, N]``.

    Mean over agents (by linearity, the GAE of the mean reward with the mean value), then
    :func:`normalize` over the whole ``[T, B]`` batch. Dimensionless.
    """
    return normalize(jnp.mean(advantages, axis=-1))


def per_agent_advantage(advantages: jax.Array) -> jax.Array:
    """Per-agent advantages ``[T, B, N]`` (SPEC §6, MAT's reference trainer): agent i's own GAE,
    :func:`normalize`-d over the whole batch. Dimensionless. Each agent's ratio is weighted by
    its own advantage, so the reward modes are different credit assignments."""
    return normalize(advantages)


# ---------------------------------------------------------------------- value normalisation
VALUE_STATS_BETA = 0.99
"""EMA decay per update of :func:`update_value_stats` (about the last 100 iterations count)."""

VALUE_STATS_MIN_VAR = 1e-2
"""Lower bound of the normaliser's variance (MAPPO's ValueNorm): near-constant returns do not
blow the normalised targets up."""


@struct.dataclass
class ValueStats:
    """Running moments of the value targets (debiased EMAs, as MAPPO's ``ValueNorm``). All
    ``[]`` float32; the zero state means mean 0, std 1."""

    mean: jax.Array  # EMA of the returns (biased towards 0)
    mean_sq: jax.Array  # EMA of the squared returns
    debias: jax.Array  # 1 - beta^updates: divides the EMAs into unbiased estimates

    @classmethod
    def zeros(cls) -> "ValueStats":
        z = jnp.zeros((), jnp.float32)
        return cls(mean=z, mean_sq=z, debias=z)


def update_value_stats(stats: ValueStats, returns: jax.Array, beta: float = VALUE_STATS_BETA) -> ValueStats:
    """``stats`` after one batch of value targets ``returns [...]`` (return units)."""
    return ValueStats(mean=beta * stats.mean + (1.0 - beta) * jnp.mean(returns),
                      mean_sq=beta * stats.mean_sq + (1.0 - beta) * jnp.mean(jnp.square(returns)),
                      debias=beta * stats.debias + (1.0 - beta))


def value_moments(stats: ValueStats) -> tuple[jax.Array, jax.Array]:
    """``(mean, std)`` float32 scalars of the normaliser (0 and 1 before the first update)."""
    seen = stats.debias > 0
    d = jnp.where(seen, stats.debias, 1.0)
    mean = jnp.where(seen, stats.mean / d, 0.0)
    var = jnp.where(seen, jnp.maximum(stats.mean_sq / d - mean**2, VALUE_STATS_MIN_VAR), 1.0)
    return mean, jnp.sqrt(var)


def normalize_values(x: jax.Array, stats: ValueStats) -> jax.Array:
    """Return units -> the value head's standardised units (``(x - mean) / std``)."""
    mean, std = value_moments(stats)
    return (x - mean) / std


def denormalize_values(x: jax.Array, stats: ValueStats) -> jax.Array:
    """The value head's standardised units -> return units (``x * std + mean``)."""
    mean, std = value_moments(stats)
    return x * std + mean


# --------------------------------------------------------------------------------------- PPO
def ppo_loss(log_probs: jax.Array, behaviour_log_probs: jax.Array, advantages: jax.Array,
             clip: float) -> tuple[jax.Array, dict]:
    """PPO's clipped surrogate on per-agent ratios (to be minimised).

    Args:
      log_probs: ``[T, B, N]`` float32 log pi_theta(a_i | ...) of the taken actions now (nats).
      behaviour_log_probs: ``[T, B, N]`` float32 the same under the behaviour policy (rollout).
      advantages: broadcastable to ``log_probs``: ``[T, B, 1]`` for the joint advantage (every
        agent's ratio weighted by the team's advantage), ``[T, B, N]`` for per-agent ones.
      clip: PPO epsilon (Python float).
    Returns:
      ``(loss, stats)``: ``loss = -mean(min(r * A, clip(r, 1 - eps, 1 + eps) * A))`` with
      ``r = exp(log_probs - behaviour_log_probs)``, a float32 scalar; ``stats`` holds float32
      scalars ``approx_kl`` (``mean(old - new)``, nats), ``clip_frac`` (fraction of ratios
      outside the band) and ``ratio_max_dev`` (``max |r - 1|``; 0 on the first minibatch).
    """
    ratio = jnp.exp(log_probs - behaviour_log_probs)
    adv = advantages
    surrogate = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * adv))
    stats = {
        "approx_kl": jnp.mean(behaviour_log_probs - log_probs),
        "clip_frac": jnp.mean(jnp.abs(ratio - 1.0) > clip),
        "ratio_max_dev": jnp.max(jnp.abs(ratio - 1.0)),
    }
    return surrogate, stats


def value_loss(values: jax.Array, returns: jax.Array, huber_delta: float) -> jax.Array:
    """Huber value loss (MAT's choice; not clipped), a float32 scalar.

    Args:
      values: ``[...]`` float32 V predicted now. returns: same shape, the GAE targets.
      huber_delta: the Huber threshold (Python float, return units): quadratic
        ``0.5 * e^2`` for ``|e| <= delta``, linear ``0.5 * delta^2 + delta * (|e| - delta)`` above.
    Returns:
      the mean over all elements of the Huber loss of ``values - returns``.
    """
    return jnp.mean(optax.huber_loss(values, returns, delta=huber_delta))


def entropy_bonus(entropy: jax.Array) -> jax.Array:
    """Mean of the per-agent entropies ``entropy [...]`` (nats), a float32 scalar; the trainer
    *subtracts* ``entropy_coef * entropy_bonus(...)`` from the loss."""
    return jnp.mean(entropy)


# ---------------------------------------------------------------------------------------- BC
def label_log_probs(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """``log_softmax(logits)[label]``: ``logits [..., A]`` float32, ``labels [...]`` int in
    ``0..A-1`` -> ``[...]`` float32 log-probabilities (nats).

    The teacher-forced decoder's own operations, so on its ``logits`` it gives the same bits.
    """
    logp_all = jax.nn.log_softmax(logits, axis=-1)
    return jnp.take_along_axis(logp_all, labels[..., None].astype(jnp.int32), axis=-1)[..., 0]


def bc_loss(logits: jax.Array, labels: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Behaviour-cloning cross-entropy ``-log pi(a* | ô, a*_<k)``, a float32 scalar (nats).

    Args:
      logits: ``[..., A]`` float32 teacher-forced decoder logits (``EvalOutput.logits``, with
        the expert actions as the decoder's inputs, in the rollout's decoding order).
      labels: ``[...]`` int expert actions a*, the same ones fed to the decoder.
      mask: ``[...]`` bool or None: the mean runs over the True positions only (0 when none);
        None: over all positions.
    """
    return negative_log_likelihood(label_log_probs(logits, labels), mask)


def negative_log_likelihood(log_probs: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """``-mean(log_probs)`` (over the True positions of ``mask``; 0 when none), a float32 scalar.

    :func:`bc_loss` from the labels' log-probs (``EvalOutput.log_probs`` of the teacher-forced
    pass on the labels): the trainer's path, so XLA does not fuse a second log-softmax.
    """
    if mask is None:
        return -jnp.mean(log_probs)
    mask = mask.astype(bool)
    return -jnp.sum(jnp.where(mask, log_probs, 0.0)) / jnp.maximum(jnp.sum(mask), 1)
