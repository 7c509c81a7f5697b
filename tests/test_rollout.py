"""The rollout engine (env/rollout.py): one instance convention, auto-reset, truncation values,
batched maps, compile-once."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from env.environment import Environment
from env.map_specs import load_map
from env.observation import make_observation_tables
from env.rollout import make_evaluation, make_rollout, reset_episodes, reset_streams
from env.types import EnvConfig
from experts.policies import PIBTPolicy, RandomPolicy
from separ_jax.model.api import SeparModel
from separ_jax.model.config import make_config
from experts.registry import make_teacher
from separ_jax.policy import Labelled, SeparPolicy

N = 4


@pytest.fixture(scope="module")
def env():
    return Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=N, max_steps=12))


@pytest.fixture(scope="module")
def model():
    return SeparModel(make_config("tiny", fov=5))


def trees_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def test_every_policy_gets_the_same_instances_from_the_same_keys(env, model):
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    separ = SeparPolicy(model, N, 5)
    starts = [reset_episodes(env, p, keys, env.params)[0] for p in (PIBTPolicy(N), RandomPolicy(N), separ)]
    assert trees_equal(starts[0].env, starts[1].env) and trees_equal(starts[0].env, starts[2].env)
    # PIBT's tie-breaks (the policy side of an instance) are the same for PIBT and for SePar's expert.
    assert trees_equal(starts[0].policy, starts[2].policy.expert)
    # Instance i depends on keys[i] only: a smaller batch plays the same first instances.
    fewer, _ = reset_episodes(env, PIBTPolicy(N), keys[:2], env.params)
    assert trees_equal(fewer.env, jax.tree.map(lambda x: x[:2], starts[0].env))


def test_expert_driven_separ_replays_the_pibt_episode_exactly(env, model):
    # The same instances by construction, end to end: SePar driven by its PIBT labels and PIBT
    # itself, evaluated from the same keys, produce identical episodes.
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    params = model.init(jax.random.PRNGKey(0), N)
    tables = make_observation_tables(env)
    emit = lambda s: s.state.positions
    pibt_metrics, _, pibt_positions = make_evaluation(env, PIBTPolicy(N), emit=emit)(None, env.params, None, keys)
    driven = Labelled(SeparPolicy(model, N, 5, mode="expert"), make_teacher("pibt", env))
    separ_metrics, _, separ_positions = make_evaluation(env, driven, emit=emit)(params, env.params, tables, keys)
    np.testing.assert_array_equal(pibt_positions, separ_positions)
    assert trees_equal(pibt_metrics, separ_metrics)
    assert float(np.sum(pibt_metrics["goals_reached"])) > 0


def test_auto_reset_starts_fresh_instances_and_keeps_the_true_final_state(env):
    short = Environment(env.grid_map, EnvConfig(num_agents=N, max_steps=4))
    policy = PIBTPolicy(N)
    start = reset_streams(short, policy, jax.random.PRNGKey(1), 2, short.params)
    run = jax.jit(make_rollout(short, policy, 10, auto_reset=True,
                               emit=lambda s: (s.done, s.state.time, s.next_state.time)))
    final, (done, time_before, time_after) = run(None, short.params, None, start, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(done[:, 0], [t % 4 == 3 for t in range(10)])
    np.testing.assert_array_equal(time_before[:, 0], [t % 4 for t in range(10)])
    assert np.all(time_after[done] == 4)  # the ended episode's own final state
    np.testing.assert_array_equal(final.env.time, [2, 2])


def test_truncation_values_only_on_truncating_steps(env, model):
    short = Environment(env.grid_map, EnvConfig(num_agents=N, max_steps=3))
    policy = Labelled(SeparPolicy(model, N, 5), make_teacher("pibt", short))
    params = model.init(jax.random.PRNGKey(0), N)
    tables = make_observation_tables(short)
    start = reset_streams(short, policy, jax.random.PRNGKey(1), 2, short.params)
    run = jax.jit(make_rollout(short, policy, 7, auto_reset=True, bootstrap=True,
                               emit=lambda s: (s.info.truncated, s.final_values, s.extras["reset"])))
    _, (truncated, final_values, reset) = run(params, short.params, tables, start, jax.random.PRNGKey(2))
    assert np.all(final_values[~truncated] == 0) and np.all(final_values[truncated] != 0)
    # The observation after a truncation starts an episode: the LSTM carry is reset there.
    np.testing.assert_array_equal(reset[:, :, 0], np.concatenate([[True], truncated[:-1, :].all(1)])[:, None].repeat(2, 1))
    with pytest.raises(ValueError, match="bootstrap_values"):
        make_rollout(short, PIBTPolicy(N), 3, bootstrap=True)


def test_batched_maps_equal_one_map_at_a_time():
    from experts.batching import stack_params
    from experts.registry import make_policy

    maps = [load_map("warehouse_tiny")] * 2
    envs = [Environment(m, EnvConfig(num_agents=N, max_steps=16, task="lmapf")) for m in maps]
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    policy = make_policy("pibt", envs[0])
    emit = lambda s: s.next_state
    batched = make_evaluation(envs[0], policy, 16, params_axis=0, emit=emit)(
        None, stack_params([e.params for e in envs]), None, keys)
    single = make_evaluation(envs[0], policy, 16, emit=emit)(None, envs[0].params, None, keys)
    assert trees_equal(batched, single)  # metrics, done steps and every step's state


class TracedPIBT(PIBTPolicy):
    """PIBT that appends to ``traces`` each time its ``act`` is traced (a test-side compile count)."""

    def __init__(self, num_agents: int, traces: list):
        super().__init__(num_agents)
        object.__setattr__(self, "traces", traces)

    def act(self, *args, **kw):
        self.traces.append(1)
        return super().act(*args, **kw)


def test_an_evaluation_compiles_once(env):
    traces = []
    run = make_evaluation(env, TracedPIBT(N, traces))
    for seed in range(3):
        metrics, done_step, _ = run(None, env.params, None, jax.random.split(jax.random.PRNGKey(seed), 2))
    assert len(traces) == 1
    np.testing.assert_array_equal(done_step, [12, 12])


def test_random_policy_draws_differ_per_step_and_stay_in_range(env):
    run = jax.jit(make_rollout(env, RandomPolicy(N), 6, emit=lambda s: s.actions))
    start, key = reset_episodes(env, RandomPolicy(N), jax.random.split(jax.random.PRNGKey(0), 2), env.params)
    _, actions = run(None, env.params, None, start, key)
    actions = np.asarray(actions)
    assert actions.shape == (6, 2, N) and actions.min() >= 0 and actions.max() <= 4
    assert len({a.tobytes() for a in actions}) > 1


def test_fold_in_step_keys_equal_the_old_split_keys():
    # The engine's step t key is fold_in(key, t); with partitionable threefry (jax's default)
    # that is bit-identical to split(key, T)[t], the keys of the one-scan engine before it.
    assert jax.config.jax_threefry_partitionable
    for key in (jax.random.PRNGKey(11), jax.random.key(11)):
        split = jax.random.split(key, 23)
        folded = jax.vmap(lambda t: jax.random.fold_in(key, t))(jnp.arange(23, dtype=jnp.int32))
        np.testing.assert_array_equal(jax.random.key_data(split), jax.random.key_data(folded))


def test_a_rollout_run_in_chunks_equals_one_scan(env):
    policy = RandomPolicy(N)
    start, key = reset_episodes(env, policy, jax.random.split(jax.random.PRNGKey(4), 2), env.params)
    emit = lambda s: s.actions
    one_final, one_actions = jax.jit(make_rollout(env, policy, 10, emit=emit))(None, env.params, None, start, key)
    chunk = jax.jit(make_rollout(env, policy, 5, emit=emit))
    mid, first = chunk(None, env.params, None, start, key, 0)
    final, second = chunk(None, env.params, None, mid, key, 5)
    assert trees_equal(final, one_final)
    np.testing.assert_array_equal(np.concatenate([first, second]), one_actions)


def _one_scan_evaluation(env, policy, steps, emit=None):
    """The pre-chunking evaluation: every step in one jitted scan with ``done [T, B]`` stacked."""
    from env.rollout import first_done_step

    rollout = make_rollout(env, policy, steps, emit=lambda s: (s.done, emit(s) if emit else None))

    @jax.jit
    def run(env_params, keys):
        start, run_key = reset_episodes(env, policy, keys, env_params)
        final, (done, emitted) = rollout(None, env_params, None, start, run_key)
        return jax.vmap(env.metrics, in_axes=(0, None))(final.env, env_params), first_done_step(done), emitted

    return run


@pytest.mark.parametrize("task, policy", [("mapd", RandomPolicy(N)), ("mapf", PIBTPolicy(N))])
def test_a_chunked_evaluation_equals_the_one_scan_evaluation(task, policy):
    # chunk 4 does not divide 23 steps: five chunks of 4 and a remainder of 3. mapf episodes
    # end early (done_step < T), which must be found in whichever chunk it falls.
    steps = 23
    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=N, max_steps=steps, task=task))
    keys = jax.random.split(jax.random.PRNGKey(9), 3)
    emit = lambda s: s.state.positions
    # One policy per task keeps the compiles few: random actions stress the env's paths in
    # mapd, PIBT ends mapf episodes early.
    want_metrics, want_done, want_positions = _one_scan_evaluation(env, policy, steps, emit)(env.params, keys)
    run = make_evaluation(env, policy, emit=emit, chunk=4)
    assert sorted(run.programs) == [3, 4]
    metrics, done_step, positions = run(None, env.params, None, keys)
    assert trees_equal(metrics, want_metrics)
    np.testing.assert_array_equal(done_step, want_done)
    np.testing.assert_array_equal(positions, want_positions)
    _, plain_done, nothing = make_evaluation(env, policy, chunk=4)(None, env.params, None, keys)
    assert nothing is None
    np.testing.assert_array_equal(plain_done, want_done)
    if task == "mapf":
        assert np.any(np.asarray(want_done) < steps)  # the early end was exercised


def test_evaluation_memory_does_not_grow_with_the_episode_length(env):
    # Steps = 10 * chunk + 3 compile two rollout programs (chunk, remainder), each once, whose
    # sizes do not depend on the episode length: memory is that of one chunk.
    traces = []
    policy = PIBTPolicy(N)
    chunk = 4
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    sizes = {}
    for steps in (10 * chunk + 3, 30 * chunk + 3):
        traces.clear()
        long = Environment(env.grid_map, EnvConfig(num_agents=N, max_steps=steps, task="lmapf"))
        run = make_evaluation(long, TracedPIBT(N, traces), chunk=chunk)
        for seed in range(2):
            _, done_step, _ = run(None, long.params, None, jax.random.split(jax.random.PRNGKey(seed), 2))
        np.testing.assert_array_equal(done_step, [steps, steps])
        assert len(traces) <= 2 and sorted(run.programs) == [3, chunk]
        start, run_key = reset_episodes(long, policy, keys, long.params)
        done0 = jnp.full((2,), steps, jnp.int32)
        compiled = run.programs[chunk].lower(None, long.params, None, start, run_key, jnp.int32(0), done0).compile()
        analysis = compiled.memory_analysis()
        if analysis is None:
            pytest.skip("this backend reports no memory analysis")
        sizes[steps] = (analysis.output_size_in_bytes, analysis.temp_size_in_bytes)
    assert len(set(sizes.values())) == 1, sizes
