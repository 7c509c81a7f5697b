"""Training: rollout + GAE + PPO + behaviour cloning as one pure, jittable iteration (SPEC §6).

``make_train(config)`` returns ``train(key) -> (runner, metrics)`` which runs all
``config.iterations`` inside one ``lax.scan`` (PureJaxRL's shape). The CLI uses the same pieces
through :class:`Trainer`: ``init(key)`` and a jitted ``run_chunk(runner)`` that scans
``config.chunk`` iterations between host returns (logging, checkpoints, progress).

One iteration:
  1. rollout of T steps over B vmapped environments: observation, the expert's label for the
     state (PIBT, DAgger-style: the expert labels the states the *policy* visits), the decoding
     order, cached autoregressive decoding, env step, auto-reset at episode end (LSTM carries
     reset there). Optionally (``loss.bc_source`` ``expert``/``both``) a second rollout driven by
     the expert, for BC on expert-visited states.
  2. GAE per agent; the *joint* advantage is the mean over agents of the per-agent advantages
     (= GAE of the mean reward with the mean value, by linearity), normalised over the batch.
     Time-limit truncation is bootstrapped with the value of the true final state (computed
     only on steps where some episode was truncated), never treated as a terminal.
  3. ``ppo.epochs`` x ``ppo.minibatches`` (over environments; each minibatch keeps whole
     trajectories so the LSTM replays from the carry stored at the rollout's start). Per-agent
     ratios are taken in the rollout's own decoding order (the order is stored with the
     transition; agents are never reshuffled between rollout and update). Loss:
     ``rl_weight * (clipped surrogate + value_coef * Huber(value - return) - entropy_coef *
     entropy) + bc_weight(it) * BC`` with BC = -log pi(a* | ô, a*_<k) by teacher forcing in the
     same order. The value loss is a Huber loss (MAT's choice), not clipped.
  4. A non-finite loss or parameter skips the update and raises a sticky ``nonfinite`` flag;
     the driver stops and keeps the last good checkpoint.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import NamedSharding, PartitionSpec

from env.environment import Environment
from env.maps import load_map
from env.types import EnvConfig, EnvState
from experts import pibt
from separ_jax import parallel
from separ_jax.config import TrainConfig
from separ_jax.model.api import SeparModel
from separ_jax.model.config import make_config
from separ_jax.model.network import SeparNetwork
from separ_jax.model.types import LSTMCarry
from separ_jax.observe import make_observer


@struct.dataclass
class Actors:
    """Environments and recurrent state of one rollout stream (``[B, ...]``)."""

    env: EnvState  # [B] batched env states
    expert: Any  # [B] PIBT states
    carry: LSTMCarry  # [B, N, L] LSTM carry before the next observation
    reset: jax.Array  # [B, N] bool: the next observation starts an episode


@struct.dataclass
class RunnerState:
    """Everything training carries from one iteration to the next (checkpointed whole)."""

    params: Any
    opt_state: Any
    policy: Actors  # the policy-driven rollout stream
    expert: Actors  # the expert-driven stream (used when loss.bc_source is expert/both)
    key: jax.Array  # uint32[2] raw PRNG key (serialisable)
    iteration: jax.Array  # [] int32 iterations done
    nonfinite: jax.Array  # [] bool sticky: a non-finite loss or parameter was met


@struct.dataclass
class Transition:
    """One rollout step for B envs (stacked to ``[T, B, ...]`` by the scan)."""

    obs: jax.Array  # [B, N, 13, m, m]
    reset: jax.Array  # [B, N] bool, this observation starts an episode
    order: jax.Array  # [B, N] int32 decoding order used (position -> agent)
    actions: jax.Array  # [B, N] int32 executed actions
    log_probs: jax.Array  # [B, N] behaviour log-probs (0 for expert-driven steps)
    values: jax.Array  # [B, N] V(s_t) per agent
    rewards: jax.Array  # [B, N]
    terminated: jax.Array  # [B] bool
    truncated: jax.Array  # [B] bool
    final_values: jax.Array  # [B, N] V of the true final state where truncated, else 0
    expert_actions: jax.Array  # [B, N] int32 PIBT labels for s_t
    reached: jax.Array  # [B, N] bool goal events this step
    delivered: jax.Array  # [B, N] bool
    blocked: jax.Array  # [B, N] bool


def env_config_of(config: TrainConfig) -> EnvConfig:
    e = config.env
    return EnvConfig(num_agents=e.agents, max_steps=e.episode_steps, task=e.task, collision=e.collision,
                     reward_mode=e.reward_mode, reward_alpha=e.reward_alpha, goal_reward=e.goal_reward)


def bc_weight_at(config: TrainConfig, iteration: jax.Array) -> jax.Array:
    """Linear schedule from ``bc_weight`` to ``bc_weight_final`` over ``bc_decay_iterations``."""
    loss = config.loss
    if loss.bc_decay_iterations <= 0:
        return jnp.float32(loss.bc_weight)
    frac = jnp.clip(iteration / loss.bc_decay_iterations, 0.0, 1.0)
    return jnp.float32(loss.bc_weight + frac * (loss.bc_weight_final - loss.bc_weight))


def _where_tree(mask_b: jax.Array, a, b):
    """Per-environment select of two batched pytrees (``mask_b [B]``)."""

    def sel(x, y):
        m = mask_b.reshape(mask_b.shape + (1,) * (x.ndim - 1))
        return jnp.where(m, x, y)

    return jax.tree.map(sel, a, b)


def decoding_order(mode: str, key: jax.Array, env_params, env_states: EnvState, expert_states) -> jax.Array:
    """``[B, N]`` int32 decoding orders (position -> agent) for a batch of environments.

    ``mode`` (static): ``index`` (0..N-1), ``random`` (a fresh permutation per environment
    from ``key``) or ``priority`` (the PIBT expert's priority order of each state).
    """
    b, n = env_states.positions.shape[:2]
    if mode == "random":
        return jax.vmap(lambda k: jax.random.permutation(k, n))(jax.random.split(key, b)).astype(jnp.int32)
    if mode == "priority":
        return jax.vmap(pibt.priority_order, in_axes=(None, 0, 0))(env_params, env_states, expert_states).astype(jnp.int32)
    return jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (b, n))


class Trainer:
    """Builds the environment, observer, expert, model and optimiser of a config once."""

    def __init__(self, config: TrainConfig, grid_map=None):
        self.config = config
        self.grid_map = grid_map if grid_map is not None else load_map(config.env.map)
        self.env = Environment(self.grid_map, env_config_of(config))
        self.observe = make_observer(self.env, config.env.fov)
        self.model = SeparModel(make_config(config.model, fov=config.env.fov))
        self.optimizer = optax.chain(
            optax.clip_by_global_norm(config.ppo.max_grad_norm),
            optax.adam(config.ppo.lr, eps=1e-5),
        )
        self.traces = 0
        self.mesh = None  # a data-parallel mesh when the config spreads the envs over devices
        if config.devices != 1:
            devices = parallel.resolve_devices(config.devices, config.num_envs)
            self.mesh = parallel.data_mesh(devices) if len(devices) > 1 else None
        if self.mesh is None:
            self.run_chunk = jax.jit(self._run_chunk, static_argnums=1)
        else:
            # Fixed in/out layouts: the state keeps its sharding from chunk to chunk (one compile).
            shardings = parallel.runner_shardings(jax.eval_shape(self.init, jax.random.PRNGKey(0)), self.mesh)
            replicated = NamedSharding(self.mesh, PartitionSpec())
            self.run_chunk = jax.jit(self._run_chunk, static_argnums=1, in_shardings=(shardings,),
                                     out_shardings=(shardings, replicated))

    # ------------------------------------------------------------------------ state
    def place(self, runner: RunnerState) -> RunnerState:
        """``runner`` laid out for :attr:`run_chunk`: sharded over the devices of a data-parallel
        config (:mod:`separ_jax.parallel`), unchanged on one device."""
        if self.mesh is None:
            return runner
        return parallel.shard(runner, self.mesh)

    def _fresh_actors(self, key: jax.Array) -> Actors:
        b, n = self.config.num_envs, self.config.env.agents
        k_env, k_exp = jax.random.split(key)
        envs = jax.vmap(self.env.reset, in_axes=(0, None))(jax.random.split(k_env, b), self.env.params)
        experts = jax.vmap(pibt.init, in_axes=(0, None))(jax.random.split(k_exp, b), n)
        return Actors(env=envs, expert=experts, carry=self.model.initial_carry(b, n), reset=jnp.ones((b, n), bool))

    def init(self, key: jax.Array) -> RunnerState:
        """Fresh training state. ``key``: raw ``uint32[2]`` key (``jax.random.PRNGKey``)."""
        k_params, k_pol, k_exp, key = jax.random.split(key, 4)
        params = self.model.init(k_params, self.config.env.agents)
        return RunnerState(
            params=params, opt_state=self.optimizer.init(params), policy=self._fresh_actors(k_pol),
            expert=self._fresh_actors(k_exp), key=key, iteration=jnp.int32(0), nonfinite=jnp.array(False),
        )

    # ---------------------------------------------------------------------- rollout
    def _rollout(self, params, actors: Actors, key: jax.Array, driver: str):
        """T steps of B envs, acting with the policy (``driver='policy'``) or the expert."""
        cfg = self.config
        b, n = cfg.num_envs, cfg.env.agents
        env_params = self.env.params
        obs_batch = jax.vmap(self.observe, in_axes=(None, 0))

        def body(actors: Actors, key):
            k_order, k_act, k_step, k_reset = jax.random.split(key, 4)
            obs = obs_batch(env_params, actors.env)
            labels, expert_next = jax.vmap(pibt.plan, in_axes=(None, 0, 0))(env_params, actors.env, actors.expert)
            order = decoding_order(cfg.loss.order, k_order, env_params, actors.env, actors.expert)
            if driver == "policy":
                out = self.model.act(params, obs, actors.carry, actors.reset, None, order, k_act)
                actions, log_probs, values, carry = out.actions, out.log_probs, out.values, out.carry
            else:
                feats = self.model.features(params, obs, actors.carry, actors.reset)
                actions, carry = labels, feats.carry
                log_probs = values = jnp.zeros((b, n), jnp.float32)
            step = jax.vmap(self.env.step, in_axes=(0, 0, 0, None))
            nxt, rewards, done, info = step(jax.random.split(k_step, b), actors.env, actions, env_params)

            if driver == "policy":
                def final_values():
                    enc = self.model.encode(params, obs_batch(env_params, nxt), carry, jnp.zeros((b, n), bool))
                    return jnp.where(info.truncated[:, None], enc.values, 0.0)

                finals = jax.lax.cond(jnp.any(info.truncated), final_values, lambda: jnp.zeros((b, n), jnp.float32))
            else:
                finals = jnp.zeros((b, n), jnp.float32)
            def auto_reset():  # episodes end together (fixed length): reset only on those steps
                fresh = self._fresh_actors(k_reset)
                return _where_tree(done, fresh.env, nxt), _where_tree(done, fresh.expert, expert_next)

            env_next, expert_next = jax.lax.cond(jnp.any(done), auto_reset, lambda: (nxt, expert_next))
            actors_next = Actors(env=env_next, expert=expert_next, carry=carry, reset=jnp.broadcast_to(done[:, None], (b, n)))
            transition = Transition(
                obs=obs, reset=actors.reset, order=order, actions=actions, log_probs=log_probs, values=values,
                rewards=rewards, terminated=info.terminated, truncated=info.truncated, final_values=finals,
                expert_actions=labels, reached=info.reached_goal, delivered=info.delivered, blocked=info.blocked,
            )
            return actors_next, transition

        return jax.lax.scan(body, actors, jax.random.split(key, cfg.rollout_steps))

    # --------------------------------------------------------------------- learning
    def _advantages(self, traj: Transition, last_values: jax.Array):
        """Per-agent GAE ``[T, B, N]`` and returns; joint advantage ``[T, B]``."""
        gamma, lam = self.config.ppo.gamma, self.config.ppo.gae_lambda
        next_values = jnp.concatenate([traj.values[1:], last_values[None]], axis=0)
        next_values = jnp.where(traj.truncated[..., None], traj.final_values, next_values)
        not_terminal = 1.0 - traj.terminated[..., None].astype(jnp.float32)
        continues = 1.0 - (traj.terminated | traj.truncated)[..., None].astype(jnp.float32)
        deltas = traj.rewards + gamma * next_values * not_terminal - traj.values

        def back(acc, xs):
            delta, cont = xs
            acc = delta + gamma * lam * cont * acc
            return acc, acc

        _, adv = jax.lax.scan(back, jnp.zeros_like(last_values), (deltas, continues), reverse=True)
        returns = adv + traj.values
        joint = jnp.mean(adv, axis=-1)
        joint = (joint - joint.mean()) / (joint.std() + 1e-8)
        return joint, returns

    def _sequence_pass(self, params, obs, carry0, reset, order, action_sets):
        """Features over the trajectory, one encoder pass, one teacher-forced decoder pass per
        action set. Returns ``(values [T,b,N], [(log_probs, entropy) per set])``."""
        t, b, n = obs.shape[:3]
        feats = self.model.features_sequence(params, obs, carry0, reset)
        flat = lambda x: x.reshape((t * b, *x.shape[2:]))
        mask = jnp.ones((t * b, n), bool)
        rep, values = self.model.network.apply(params, flat(feats.z), mask, method=SeparNetwork.encode)
        outs = []
        for actions in action_sets:
            dec = self.model.decode_teacher_forced(params, rep, mask, flat(order), flat(actions))
            outs.append((dec.log_probs.reshape(t, b, n), dec.entropy.reshape(t, b, n)))
        return values.reshape(t, b, n), outs

    def _loss(self, params, batch, bc_weight):
        cfg = self.config
        ppo = cfg.ppo
        traj, carry0, joint_adv, returns, expert_batch = batch
        use_rl = cfg.loss.rl_weight > 0
        values, ((logp, entropy), (logp_expert, _)) = self._sequence_pass(
            params, traj.obs, carry0, traj.reset, traj.order, [traj.actions, traj.expert_actions])
        ratio = jnp.exp(logp - traj.log_probs)
        adv = joint_adv[..., None]
        surrogate = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - ppo.clip, 1.0 + ppo.clip) * adv))
        value_loss = jnp.mean(optax.huber_loss(values, returns, delta=ppo.huber_delta))
        mean_entropy = jnp.mean(entropy)
        rl = surrogate + ppo.value_coef * value_loss - ppo.entropy_coef * mean_entropy
        bc_terms = [-jnp.mean(logp_expert)] if cfg.loss.bc_source in ("visited", "both") else []
        if expert_batch is not None:
            e_traj, e_carry0 = expert_batch
            _, ((e_logp, _),) = self._sequence_pass(params, e_traj.obs, e_carry0, e_traj.reset, e_traj.order, [e_traj.expert_actions])
            bc_terms.append(-jnp.mean(e_logp))
        bc = sum(bc_terms) / len(bc_terms)
        total = (cfg.loss.rl_weight * rl if use_rl else 0.0) + bc_weight * bc
        stats = {
            "loss": total, "policy_loss": surrogate, "value_loss": value_loss, "entropy": mean_entropy, "bc_loss": bc,
            "approx_kl": jnp.mean(traj.log_probs - logp), "clip_frac": jnp.mean(jnp.abs(ratio - 1.0) > ppo.clip),
            "ratio_max_dev": jnp.max(jnp.abs(ratio - 1.0)),
        }
        return total, stats

    def _update(self, runner: RunnerState, traj, carry0, joint_adv, returns, expert_traj, expert_carry0, key):
        cfg = self.config
        mb = cfg.ppo.minibatches
        size = cfg.num_envs // mb
        bc_weight = bc_weight_at(cfg, runner.iteration)
        grad_fn = jax.value_and_grad(self._loss, has_aux=True)

        def take(tree, idx, axis):
            return jax.tree.map(lambda x: jnp.take(x, idx, axis=axis), tree)

        def epoch(carry, k):
            params, opt_state, bad = carry
            perm = jax.random.permutation(k, cfg.num_envs).reshape(mb, size)

            def minibatch(carry, idx):
                params, opt_state, bad = carry
                batch = (take(traj, idx, 1), take(carry0, idx, 0), jnp.take(joint_adv, idx, 1), jnp.take(returns, idx, 1),
                         None if expert_traj is None else (take(expert_traj, idx, 1), take(expert_carry0, idx, 0)))
                (loss, stats), grads = grad_fn(params, batch, bc_weight)
                updates, new_opt = self.optimizer.update(grads, opt_state, params)
                new_params = optax.apply_updates(params, updates)
                finite = jnp.isfinite(loss) & jnp.all(jnp.array([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(new_params)]))
                params = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new_params, params)
                opt_state = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new_opt, opt_state)
                return (params, opt_state, bad | ~finite), stats

            return jax.lax.scan(minibatch, (params, opt_state, bad), perm)

        (params, opt_state, bad), stats = jax.lax.scan(
            epoch, (runner.params, runner.opt_state, runner.nonfinite), jax.random.split(key, cfg.ppo.epochs))
        first = jax.tree.map(lambda x: x[0, 0], stats)
        mean = jax.tree.map(jnp.mean, stats)
        mean["ratio_max_dev_first_minibatch"] = first["ratio_max_dev"]
        mean["bc_weight"] = bc_weight
        return params, opt_state, bad, mean

    def iteration(self, runner: RunnerState) -> tuple[RunnerState, dict]:
        """One rollout-and-update iteration (pure). Returns the new state and scalar metrics."""
        cfg = self.config
        key = runner.key
        key, k_roll, k_eroll, k_upd = jax.random.split(key, 4)
        start = runner.policy
        policy, traj = self._rollout(runner.params, start, k_roll, "policy")
        b, n = cfg.num_envs, cfg.env.agents
        last = self.model.encode(runner.params, jax.vmap(self.observe, in_axes=(None, 0))(self.env.params, policy.env),
                                 policy.carry, policy.reset).values
        joint_adv, returns = self._advantages(traj, last)
        expert_stream, expert_traj, expert_carry0 = runner.expert, None, None
        if cfg.loss.bc_source in ("expert", "both"):
            expert_carry0 = runner.expert.carry
            expert_stream, expert_traj = self._rollout(runner.params, runner.expert, k_eroll, "expert")
        params, opt_state, bad, stats = self._update(runner, traj, start.carry, joint_adv, returns, expert_traj, expert_carry0, k_upd)
        steps = cfg.rollout_steps * b
        metrics = dict(stats)
        metrics.update(
            reward=jnp.mean(traj.rewards),
            throughput=jnp.sum(traj.reached) / steps,
            deliveries_per_step=jnp.sum(traj.delivered) / steps,
            collisions_per_step=jnp.sum(traj.blocked) / steps,
            expert_agreement=jnp.mean(traj.actions == traj.expert_actions),
            value_mean=jnp.mean(traj.values),
            nonfinite=bad,
        )
        runner = runner.replace(params=params, opt_state=opt_state, policy=policy, expert=expert_stream, key=key,
                                iteration=runner.iteration + 1, nonfinite=bad)
        return runner, metrics

    def _run_chunk(self, runner: RunnerState, length: int):
        """``length`` iterations in one ``lax.scan`` (jitted as :attr:`run_chunk`, length static)."""
        self.traces += 1  # runs only while tracing: counts compilations
        return jax.lax.scan(lambda r, _: self.iteration(r), runner, None, length=length)


_TRAINERS: dict = {}


def trainer_for(config: TrainConfig) -> Trainer:
    """The :class:`Trainer` of a config, built once per process (its jitted chunk is reused).

    Fields that only the driver reads (run length, checkpoint and evaluation cadence, the seed
    of the initial state) do not change the compiled iteration, so they are not part of the
    cache key.
    """
    key = dataclasses.replace(config, iterations=1, checkpoint_every=1, eval_episodes=0, seed=0)
    if key not in _TRAINERS:
        _TRAINERS[key] = Trainer(config)
    return _TRAINERS[key]


def make_train(config: TrainConfig):
    """``train(key) -> (RunnerState, metrics)``: all ``config.iterations`` in one ``lax.scan``.

    ``key`` is a raw ``uint32[2]`` key; ``metrics`` holds ``[K]`` arrays per metric name.
    The function builds its state inside, so it runs on one device whatever ``devices`` says;
    for data-parallel runs use :class:`Trainer` (``place`` + ``run_chunk``) or the driver.
    """
    trainer = Trainer(config)

    def train(key):
        runner = trainer.init(key)
        return jax.lax.scan(lambda r, _: trainer.iteration(r), runner, None, length=config.iterations)

    return train


