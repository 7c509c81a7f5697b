"""Training: rollout + GAE + PPO + behaviour cloning as one pure, jittable iteration (SPEC §6)::

    train = make_train(config)                       # all iterations in one lax.scan
    runner, metrics = jax.jit(train)(jax.random.PRNGKey(0))
    trainer = Trainer(config)                        # the same pieces for the driver:
    runner, metrics = trainer.run_chunk(trainer.init(key), length=10)

One iteration (:meth:`Trainer.iteration`): a rollout of T steps over B environments with
auto-reset (:func:`env.rollout.make_rollout`), the behaviour policy sampling and the teacher
``loss.expert`` labelling every visited state (:class:`separ_jax.policy.Labelled`), optionally a
second stream driven by the teacher (``loss.bc_source`` ``expert``/``both``); GAE per agent
(:meth:`Trainer.advantages`); ``ppo.epochs`` x ``ppo.minibatches`` updates of the clipped
surrogate, value and entropy terms plus ``bc_weight(it)`` times the teacher's cross-entropy
(:mod:`separ_jax.losses`), each minibatch whole trajectories replayed from the LSTM carry at the
rollout's start. A non-finite loss or parameter skips the update and raises a sticky
``nonfinite`` flag. The map constants and observation tables are arguments of the compiled
chunk, not constants baked into it.

With ``env.map = "generated:FAMILY"`` (:mod:`env.mazegen`) each chunk trains on its own
generated map, the map of the run's seed and the chunk's first iteration, laid out to one shape
so the chunk compiles once; the chunk first restarts both streams on it
(:meth:`Trainer.switch_map`). One map per compiled call keeps every program's ``[H, W]`` map.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import NamedSharding, PartitionSpec

from env import mazegen
from env.environment import Environment
from env.map_specs import load_map
from env.observation import make_observation_tables, observe_batch
from env.rollout import RolloutState, StepRecord, make_rollout, reset_streams
from experts.registry import make_teacher
from separ_jax import losses, parallel
from separ_jax.config import TrainConfig
from separ_jax.model.api import SeparModel
from separ_jax.model.geometry import Geometry
from separ_jax.policy import Labelled, SeparPolicy


@struct.dataclass
class RunnerState:
    """Everything training carries from one iteration to the next (checkpointed whole)."""

    params: Any  # first: policy files read a checkpoint's parameters as its first arrays
    opt_state: Any
    policy: RolloutState  # the policy-driven rollout stream ([B] envs + LabelledState)
    expert: RolloutState  # the teacher-driven stream (used when loss.bc_source is expert/both)
    key: jax.Array  # uint32[2] raw PRNG key (serialisable)
    iteration: jax.Array  # [] int32 iterations done
    nonfinite: jax.Array  # [] bool sticky: a non-finite loss or parameter was met
    # Running moments of the value targets (ppo.value_norm), else None (no arrays); last, where
    # policy files read them.
    value_stats: Any = None


@struct.dataclass
class Transition:
    """One rollout step for B envs (stacked to ``[T, B, ...]`` by the scan)."""

    obs: jax.Array  # [B, N, NUM_CHANNELS, m, m] (env.observation.NUM_CHANNELS)
    positions: jax.Array  # [B, N, 2] int32 the agents' cells (the decoder's geometry)
    reset: jax.Array  # [B, N] bool, this observation starts an episode
    order: jax.Array  # [B, N] int32 decoding order used (position -> agent)
    actions: jax.Array  # [B, N] int32 executed actions
    log_probs: jax.Array  # [B, N] behaviour log-probs (0 for expert-driven steps)
    values: jax.Array  # [B, N] V(s_t) per agent (value-head units: standardised with ppo.value_norm)
    rewards: jax.Array  # [B, N]
    terminated: jax.Array  # [B] bool
    truncated: jax.Array  # [B] bool
    final_values: jax.Array  # [B, N] V of the true final state where truncated, else 0
    expert_actions: jax.Array  # [B, N] int32 PIBT labels for s_t
    reached: jax.Array  # [B, N] bool goal events this step
    delivered: jax.Array  # [B, N] bool
    blocked: jax.Array  # [B, N] bool


@struct.dataclass
class Collected:
    """What :meth:`Trainer.collect` hands to :meth:`Trainer.learn` (one iteration's data)."""

    policy: RolloutState  # the behaviour stream after the rollout
    traj: Transition  # [T, B, ...]
    carry0: Any  # LSTMCarry [B, N, L] that went into the rollout (the update replays from it)
    last_values: jax.Array  # [B, N] values of the states after the rollout (bootstrap)
    expert: RolloutState  # the expert stream (advanced only with bc_source expert/both)
    expert_traj: Any  # Transition [T, B, ...] of the expert stream, or None
    expert_carry0: Any  # its LSTM carry before the rollout, or None
    key: jax.Array  # the runner's next key
    update_key: jax.Array  # the key of the update's minibatch permutations


def transition_of(step: StepRecord) -> Transition:
    """The training view of one engine step (what the update reads)."""
    x = step.extras
    final_values = step.final_values if step.final_values is not None else jnp.zeros_like(x["values"])
    return Transition(
        obs=step.obs, positions=step.state.positions, reset=x["reset"], order=x["order"], actions=step.actions, log_probs=x["log_probs"],
        values=x["values"], rewards=step.rewards, terminated=step.info.terminated, truncated=step.info.truncated,
        final_values=final_values, expert_actions=x["expert_actions"], reached=step.info.reached_goal,
        delivered=step.info.delivered, blocked=step.info.blocked,
    )


def bc_weight_at(config: TrainConfig, iteration: jax.Array) -> jax.Array:
    """Linear schedule from ``bc_weight`` to ``bc_weight_final`` over ``bc_decay_iterations``."""
    loss = config.loss
    if loss.bc_decay_iterations <= 0:
        return jnp.float32(loss.bc_weight)
    frac = jnp.clip(iteration / loss.bc_decay_iterations, 0.0, 1.0)
    return jnp.float32(loss.bc_weight + frac * (loss.bc_weight_final - loss.bc_weight))


def _all_finite(loss: jax.Array, tree) -> jax.Array:
    """``[]`` bool: ``loss`` and every leaf of ``tree`` are finite."""
    return jnp.all(jnp.stack([jnp.isfinite(loss)] + [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _where_finite(finite: jax.Array, new, old):
    """``new`` if ``finite`` else ``old`` (whole pytrees).

    A ``lax.cond`` rather than a ``where`` per leaf: with selects, XLA fuses the whole
    and-reduction behind ``finite`` into the select of every parameter and optimiser leaf
    (~20k duplicated ops in the update program, tens of seconds of compile for nothing).
    """
    return jax.lax.cond(finite, lambda: new, lambda: old)


class Trainer:
    """Builds the environment, policies, rollouts, model and optimiser of a config once.

    Holds no mutable state: :meth:`init`, :meth:`iteration` and the jitted :attr:`run_chunk`
    are pure functions of their arguments and of this construction.
    """

    def __init__(self, config: TrainConfig, grid_map=None):
        self.config = config
        # env.map = generated:FAMILY: a stream of generated maps (module docstring); its map of
        # iteration 0 fixes the shapes and is the map of iteration() and make_train.
        self.map_stream = mazegen.parse_spec(config.env.map)[0] if mazegen.is_stream(config.env.map) else None
        if grid_map is None and self.map_stream is not None:
            grid_map = mazegen.stream_map(self.map_stream, mazegen.stream_seed(config.seed, 0))
        self.grid_map = grid_map if grid_map is not None else load_map(config.env.map)
        self.env = Environment(self.grid_map, config.env.env_config())
        self.tables = self._tables(self.env)
        self.model = SeparModel(config.model.model_config(config.env.fov))
        n, fov = config.env.num_agents, config.env.fov
        # Both streams are labelled by the teacher loss.expert (experts.registry); the expert
        # stream executes its labels.
        self.behaviour = Labelled(SeparPolicy(self.model, n, fov, order=config.loss.order, mode="sample"),
                                  make_teacher(config.loss.expert, self.env))
        self.expert_driven = Labelled(SeparPolicy(self.model, n, fov, order=config.loss.order, mode="expert"),
                                      make_teacher(config.loss.expert, self.env))
        self.rollout = make_rollout(self.env, self.behaviour, config.rollout_steps, auto_reset=True,
                                    emit=transition_of, bootstrap=True)
        self.expert_rollout = make_rollout(self.env, self.expert_driven, config.rollout_steps, auto_reset=True,
                                           emit=transition_of)
        self.optimizer = optax.chain(
            optax.clip_by_global_norm(config.ppo.max_grad_norm),
            optax.adam(config.ppo.lr, eps=1e-5),
        )
        self.mesh = None  # a data-parallel mesh when the config spreads the envs over devices
        if config.devices != 1:
            devices = parallel.resolve_devices(config.devices, config.num_envs)
            self.mesh = parallel.data_mesh(devices) if len(devices) > 1 else None
        if self.mesh is None:
            self._chunk = jax.jit(self._run_chunk, static_argnums=3)
        else:
            # Fixed in/out layouts: the state keeps its sharding from chunk to chunk (one compile).
            shardings = parallel.runner_shardings(jax.eval_shape(self.init, jax.random.PRNGKey(0)), self.mesh)
            replicated = NamedSharding(self.mesh, PartitionSpec())
            self._chunk = jax.jit(self._run_chunk, static_argnums=3, in_shardings=(shardings, replicated, replicated),
                                  out_shardings=(shardings, replicated))

    # ------------------------------------------------------------------------ state
    def place(self, runner: RunnerState) -> RunnerState:
        """``runner`` laid out for :attr:`run_chunk`: sharded over the devices of a data-parallel
        config (:mod:`separ_jax.parallel`), unchanged on one device."""
        if self.mesh is None:
            return runner
        return parallel.shard(runner, self.mesh)

    def init(self, key: jax.Array) -> RunnerState:
        """Fresh training state. ``key``: raw ``uint32[2]`` key (``jax.random.PRNGKey``)."""
        k_params, k_pol, k_exp, key = jax.random.split(key, 4)
        params = self.model.init(k_params, self.config.env.num_agents)
        b = self.config.num_envs
        return RunnerState(
            params=params, opt_state=self.optimizer.init(params),
            policy=reset_streams(self.env, self.behaviour, k_pol, b, self.env.params),
            expert=reset_streams(self.env, self.expert_driven, k_exp, b, self.env.params),
            key=key, iteration=jnp.int32(0), nonfinite=jnp.array(False),
            value_stats=losses.ValueStats.zeros() if self.config.ppo.value_norm else None,
        )

    # --------------------------------------------------------------------- learning
    def loss(self, params, batch, bc_weight, obstacles=None):
        """The training objective of one minibatch: ``(total, stats)``.

        ``batch = (traj [T, b], carry0 [b], advantages, targets [T, b, N], expert_batch)`` with
        ``advantages`` ``[T, b]`` (``joint``) or ``[T, b, N]`` (``per_agent``), ``targets`` the
        value targets in value-head units, and ``expert_batch = (expert traj, its carry0)`` or
        ``None``. ``obstacles [H, W]``: the map, for a decoder that reads the geometry (default:
        this trainer's map).
        """
        cfg = self.config
        ppo = cfg.ppo
        traj, carry0, advantages, returns, expert_batch = batch
        obstacles = self.env.params.obstacles if obstacles is None else obstacles
        geometry = lambda t: Geometry(positions=t.positions, obstacles=obstacles) if self.model.config.uses_geometry else None
        taken, labelled = self.model.evaluate_sequence_many(
            params, traj.obs, carry0, traj.reset, None, traj.order, (traj.actions, traj.expert_actions), geometry(traj))
        adv = advantages[..., None] if advantages.ndim == 2 else advantages
        surrogate, ppo_stats = losses.ppo_loss(taken.log_probs, traj.log_probs, adv, ppo.clip)
        value_loss = losses.value_loss(taken.values, returns, ppo.huber_delta)
        mean_entropy = losses.entropy_bonus(taken.entropy)
        rl = surrogate + ppo.value_coef * value_loss - ppo.entropy_coef * mean_entropy
        bc_terms = [losses.negative_log_likelihood(labelled.log_probs)] if cfg.loss.bc_source in ("visited", "both") else []
        if expert_batch is not None:
            e_traj, e_carry0 = expert_batch
            (e_labelled,) = self.model.evaluate_sequence_many(
                params, e_traj.obs, e_carry0, e_traj.reset, None, e_traj.order, (e_traj.expert_actions,),
                geometry(e_traj))
            bc_terms.append(losses.negative_log_likelihood(e_labelled.log_probs))
        bc = sum(bc_terms) / len(bc_terms)
        total = (cfg.loss.rl_weight * rl if cfg.loss.rl_weight > 0 else 0.0) + bc_weight * bc
        stats = {"loss": total, "policy_loss": surrogate, "value_loss": value_loss, "entropy": mean_entropy,
                 "bc_loss": bc, **ppo_stats}
        return total, stats

    def advantages(self, runner: RunnerState, traj: Transition, last_values: jax.Array):
        """GAE of one rollout: ``(advantages, value targets, value_stats)``.

        ``advantages``: ``[T, B]`` (``loss.advantage = joint``) or ``[T, B, N]`` (``per_agent``),
        normalised; ``targets [T, B, N]`` in value-head units; with ``ppo.value_norm`` the
        stored values are de-normalised with the stats the rollout ran with, and the targets
        normalised with the stats updated on this rollout's returns.
        """
        cfg = self.config
        values, final_values, last = traj.values, traj.final_values, last_values
        stats = runner.value_stats
        if cfg.ppo.value_norm:
            values, final_values, last = (losses.denormalize_values(x, stats) for x in (values, final_values, last))
        adv, returns = losses.gae(traj.rewards, values, last, traj.terminated, traj.truncated,
                                  final_values, cfg.ppo.gamma, cfg.ppo.gae_lambda)
        if cfg.ppo.value_norm:
            stats = losses.update_value_stats(stats, returns)
            returns = losses.normalize_values(returns, stats)
        adv = losses.per_agent_advantage(adv) if cfg.loss.advantage == "per_agent" else losses.joint_advantage(adv)
        return adv, returns, stats

    def _update(self, runner: RunnerState, traj, carry0, advantages, returns, expert_traj, expert_carry0, key,
                obstacles=None):
        cfg = self.config
        mb = cfg.ppo.minibatches
        size = cfg.num_envs // mb
        bc_weight = bc_weight_at(cfg, runner.iteration)
        grad_fn = jax.value_and_grad(self.loss, has_aux=True)

        def take(tree, idx, axis):
            return jax.tree.map(lambda x: jnp.take(x, idx, axis=axis), tree)

        def epoch(carry, k):
            perm = jax.random.permutation(k, cfg.num_envs).reshape(mb, size)

            def minibatch(carry, idx):
                params, opt_state, bad = carry
                batch = (take(traj, idx, 1), take(carry0, idx, 0), jnp.take(advantages, idx, 1), jnp.take(returns, idx, 1),
                         None if expert_traj is None else (take(expert_traj, idx, 1), take(expert_carry0, idx, 0)))
                (loss, stats), grads = grad_fn(params, batch, bc_weight, obstacles)
                updates, new_opt = self.optimizer.update(grads, opt_state, params)
                new_params = optax.apply_updates(params, updates)
                finite = _all_finite(loss, new_params)
                new_params, new_opt = _where_finite(finite, (new_params, new_opt), (params, opt_state))
                return (new_params, new_opt, bad | ~finite), stats

            return jax.lax.scan(minibatch, carry, perm)

        (params, opt_state, bad), stats = jax.lax.scan(
            epoch, (runner.params, runner.opt_state, runner.nonfinite), jax.random.split(key, cfg.ppo.epochs))
        first = jax.tree.map(lambda x: x[0, 0], stats)
        mean = jax.tree.map(jnp.mean, stats)
        mean["ratio_max_dev_first_minibatch"] = first["ratio_max_dev"]
        mean["bc_weight"] = bc_weight
        return params, opt_state, bad, mean

    def collect(self, runner: RunnerState, env_params=None, tables=None) -> "Collected":
        """The rollout half of an iteration (pure): T steps of the behaviour stream (and of the
        expert stream with ``loss.bc_source`` expert/both) and the bootstrap values.

        ``env_params``/``tables`` default to this trainer's map (pass them to keep them out of
        the compiled program as constants).
        """
        cfg = self.config
        env_params = self.env.params if env_params is None else env_params
        tables = self.tables if tables is None else tables
        key, k_roll, k_eroll, k_upd = jax.random.split(runner.key, 4)
        policy, traj = self.rollout(runner.params, env_params, tables, runner.policy, k_roll)
        obs = observe_batch(env_params, policy.env, tables, cfg.env.fov)
        last = self.model.encode(runner.params, obs, policy.policy.inner.carry, policy.policy.inner.reset).values
        expert_stream, expert_traj, expert_carry0 = runner.expert, None, None
        if cfg.loss.bc_source in ("expert", "both"):
            expert_carry0 = runner.expert.policy.inner.carry
            expert_stream, expert_traj = self.expert_rollout(runner.params, env_params, tables, runner.expert, k_eroll)
        return Collected(policy=policy, traj=traj, carry0=runner.policy.policy.inner.carry, last_values=last,
                         expert=expert_stream, expert_traj=expert_traj, expert_carry0=expert_carry0,
                         key=key, update_key=k_upd)

    def learn(self, runner: RunnerState, collected: "Collected", obstacles=None) -> tuple[RunnerState, dict]:
        """The update half of an iteration (pure): GAE, the PPO + BC epochs on ``collected``
        and the iteration's scalar metrics. ``obstacles [H, W]``: the map (default: this
        trainer's)."""
        cfg = self.config
        obstacles = self.env.params.obstacles if obstacles is None else obstacles
        traj = collected.traj
        advantages, returns, value_stats = self.advantages(runner, traj, collected.last_values)
        params, opt_state, bad, stats = self._update(runner, traj, collected.carry0, advantages, returns,
                                                     collected.expert_traj, collected.expert_carry0,
                                                     collected.update_key, obstacles)
        steps = cfg.rollout_steps * cfg.num_envs
        metrics = dict(stats)
        metrics.update(
            reward=jnp.mean(traj.rewards),
            throughput=jnp.sum(traj.reached) / steps,
            deliveries_per_step=jnp.sum(traj.delivered) / steps,
            collisions_per_step=jnp.sum(traj.blocked) / steps,
            expert_agreement=jnp.mean(traj.actions == traj.expert_actions),
            value_mean=jnp.mean(traj.values if value_stats is None
                                else losses.denormalize_values(traj.values, runner.value_stats)),
            nonfinite=bad,
        )
        runner = runner.replace(params=params, opt_state=opt_state, policy=collected.policy,
                                expert=collected.expert, key=collected.key, iteration=runner.iteration + 1,
                                nonfinite=bad, value_stats=value_stats)
        return runner, metrics

    def iteration(self, runner: RunnerState, env_params=None, tables=None) -> tuple[RunnerState, dict]:
        """One rollout-and-update iteration (pure): :meth:`collect` then :meth:`learn`.
        Returns the new state and scalar metrics."""
        env_params = self.env.params if env_params is None else env_params
        return self.learn(runner, self.collect(runner, env_params, tables), env_params.obstacles)

    def _run_chunk(self, runner: RunnerState, env_params, tables, length: int):
        """``length`` iterations in one ``lax.scan`` (jitted as :attr:`run_chunk`, length static);
        a map stream first resets the rollout streams onto the chunk's map."""
        if self.map_stream is not None:
            runner = self.switch_map(runner, env_params)
        return jax.lax.scan(lambda r, _: self.iteration(r, env_params, tables), runner, None, length=length)

    def run_chunk(self, runner: RunnerState, length: int, map_seed: int | None = None) -> tuple[RunnerState, dict]:
        """``length`` iterations as one compiled program (one compile per ``length``); metrics
        are ``[length]`` arrays per name.

        A map stream trains on map ``map_seed`` of its family (the driver passes
        ``mazegen.stream_seed(run seed, first iteration of the chunk)``; default: that of this
        trainer's config seed and ``runner.iteration``, read from the device). Otherwise
        ``map_seed`` must be None.
        """
        if self.map_stream is None:
            if map_seed is not None:
                raise ValueError(f"run_chunk: map_seed given but {self.config.env.map} is not a map stream")
            return self._chunk(runner, self.env.params, self.tables, length)
        if map_seed is None:
            it = runner.iteration  # replicated: any one shard holds it (also on several hosts)
            iteration = int(jax.device_get(it.addressable_data(0) if hasattr(it, "addressable_data") else it))
            map_seed = mazegen.stream_seed(self.config.seed, iteration)
        env_params, tables = self.stream_params(map_seed)
        return self._chunk(runner, env_params, tables, length)

    # ------------------------------------------------------------------ map streams
    def _tables(self, env: Environment):
        """Observation tables of ``env``'s map; a stream's padded to the family's corridor bound."""
        if self.map_stream is None:
            return make_observation_tables(env)
        return make_observation_tables(env, num_corridors=mazegen.max_corridors(self.map_stream))

    def stream_params(self, map_seed: int):
        """``(EnvParams, ObservationTables)`` of the stream's map ``map_seed`` (host build, about
        10-20 ms for a maze), shaped like this trainer's own, so the compiled chunk takes them
        without recompiling.

        Raises:
          ValueError: not a map stream. RuntimeError: the map's constants do not line up.
        """
        if self.map_stream is None:
            raise ValueError(f"stream_params: {self.config.env.map} is not a map stream")
        env = Environment(mazegen.stream_map(self.map_stream, map_seed), self.config.env.env_config())
        params, tables = env.params, self._tables(env)
        shapes = lambda tree: jax.tree.map(lambda x: (x.shape, x.dtype), tree)
        if shapes((params, tables)) != shapes((self.env.params, self.tables)):
            raise RuntimeError(f"stream_params: map {map_seed} of {self.map_stream} has other shapes than the stream's")
        return params, tables

    def switch_map(self, runner: RunnerState, env_params) -> RunnerState:
        """``runner`` with both rollout streams restarted on the map of ``env_params`` (pure).

        Every environment starts a fresh episode (starts and goals drawn on the new map, LSTM
        carries reset); parameters, optimiser state, iteration and value statistics are kept.
        The keys come from splitting ``runner.key``. Learning loses nothing: each iteration's
        advantages are bootstrapped at the end of its own rollout.
        """
        key, k_pol, k_exp = jax.random.split(runner.key, 3)
        b = self.config.num_envs
        return runner.replace(
            policy=reset_streams(self.env, self.behaviour, k_pol, b, env_params),
            expert=reset_streams(self.env, self.expert_driven, k_exp, b, env_params),
            key=key,
        )


def make_train(config: TrainConfig):
    """``train(key) -> (RunnerState, metrics)``: all ``config.iterations`` in one ``lax.scan``.

    ``key`` is a raw ``uint32[2]`` key; ``metrics`` holds ``[K]`` arrays per metric name.
    The function builds its state inside, so it runs on one device whatever ``devices`` says;
    for data-parallel runs use :class:`Trainer` (``place`` + ``run_chunk``) or the driver.
    A map stream (``env.map = generated:FAMILY``) trains on its map of iteration 0 throughout:
    one scan has one map; the driver switches maps between chunks.
    """
    trainer = Trainer(config)

    def train(key):
        runner = trainer.init(key)
        return jax.lax.scan(lambda r, _: trainer.iteration(r), runner, None, length=config.iterations)

    return train
