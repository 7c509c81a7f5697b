"""Training: reproducibility, resume equivalence, non-finite stop, PPO ratio, compile-once,
checkpoint errors. All on the ``smoke`` preset (tiny model, tiny warehouse)."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

from env.errors import InputError
from separ_jax import checkpoint
from separ_jax.cli import main
from separ_jax.config import resolve_config
from separ_jax.driver import NonFiniteLoss, run_training
from separ_jax.policy_io import load_policy
from separ_jax.progress import read_metrics
from separ_jax.train import Trainer

SMOKE = ["chunk=1", "iterations=4", "checkpoint_every=1"]


def smoke(*extra):
    return resolve_config("smoke", None, [*SMOKE, *extra])


def quiet(_msg):
    pass


@pytest.fixture(scope="module")
def trainer(smoke_trainer):
    """The session's smoke trainer (tests/conftest.py): its chunk compiles once for every run
    that shares it."""
    return smoke_trainer


def train(config, out, trainer, **kw):
    return run_training(config, str(out), log=quiet, progress_stream=open(os.devnull, "w"), trainer=trainer, **kw)


def params_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_same_config_and_seed_give_identical_metrics(tmp_path, trainer):
    a = train(smoke(), tmp_path / "a", trainer, stop_after=2)
    b = train(smoke(), tmp_path / "b", trainer, stop_after=2)
    ma, mb = read_metrics(str(tmp_path / "a" / "metrics.jsonl")), read_metrics(str(tmp_path / "b" / "metrics.jsonl"))
    strip = lambda rows: [{k: v for k, v in r.items() if k != "agent_steps_per_s"} for r in rows]
    assert strip(ma) == strip(mb) and len(ma) == 2
    assert params_equal(a.runner.params, b.runner.params)
    c = train(smoke("seed=1"), tmp_path / "c", trainer, stop_after=2)
    assert not params_equal(a.runner.params, c.runner.params)


def test_resume_is_equivalent_to_an_uninterrupted_run(tmp_path, trainer):
    straight = train(smoke(), tmp_path / "straight", trainer)
    train(smoke(), tmp_path / "split", trainer, stop_after=2)
    # A torn metrics line past the checkpoint (a kill mid-write) must not survive the resume.
    with open(tmp_path / "split" / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 3, "loss": 1.0}\n{"itera')
    resumed = train(smoke(), tmp_path / "split", trainer, resume=True)
    assert resumed.iterations == straight.iterations == 4
    assert params_equal(straight.runner.params, resumed.runner.params)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "agent_steps_per_s"} for r in rows]
    assert strip(read_metrics(str(tmp_path / "straight" / "metrics.jsonl"))) == strip(read_metrics(str(tmp_path / "split" / "metrics.jsonl")))


def test_resume_of_a_checkpoint_whose_streams_hold_the_policy_state_alone(tmp_path, trainer):
    # The layout of checkpoints written when PIBT's labels came from inside the SePar policy:
    # each rollout stream's policy state is the SeparState alone (no teacher state beside it).
    from separ_jax import checkpoint

    straight = train(smoke(), tmp_path / "straight", trainer)
    train(smoke(), tmp_path / "old", trainer, stop_after=2)
    path = str(tmp_path / "old" / checkpoint.FILENAME)
    meta = checkpoint.read_meta(path)
    runner, _ = checkpoint.load(path, jax.eval_shape(trainer.init, jax.random.PRNGKey(0)))
    inner_only = runner.replace(policy=runner.policy.replace(policy=runner.policy.policy.inner),
                                expert=runner.expert.replace(policy=runner.expert.policy.inner))
    checkpoint.save(path, inner_only, meta)
    resumed = train(smoke(), tmp_path / "old", trainer, resume=True)
    assert resumed.iterations == 4 and params_equal(straight.runner.params, resumed.runner.params)


def test_ppo_ratio_is_one_on_the_first_minibatch(tmp_path, trainer):
    result = train(smoke(), tmp_path / "r", trainer, stop_after=2)
    for row in read_metrics(str(tmp_path / "r" / "metrics.jsonl")):
        # The teacher-forced pass reproduces the rollout's cached decoding up to float32 rounding.
        assert row["ratio_max_dev_first_minibatch"] <= 1e-5
    assert result.iterations == 2


def test_each_chunk_compiles_once(trainer, monkeypatch):
    traces = []  # a test-side counter: the iteration body runs in Python only while tracing
    original = trainer.iteration
    monkeypatch.setattr(trainer, "iteration", lambda *a: (traces.append(1), original(*a))[1])
    runner = trainer.init(jax.random.PRNGKey(0))
    before = trainer._chunk._cache_size()
    for _ in range(3):
        runner, _ = trainer.run_chunk(runner, 1)
    assert len(traces) <= 1 and trainer._chunk._cache_size() <= before + 1


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, trainer, monkeypatch):
    out = str(tmp_path / "nan")
    train(smoke(), out, trainer, stop_after=1)
    ckpt = os.path.join(out, checkpoint.FILENAME)
    before = open(ckpt, "rb").read()
    original = trainer.run_chunk

    def poisoned(runner, length):
        # The compiled chunk's own flag, raised from iteration 2 on: what the driver sees when
        # the program skipped a non-finite update (wrapping the host call reuses the compile).
        new_runner, metrics = original(runner, length)
        iterations = int(runner.iteration) + 1 + np.arange(length)
        return new_runner, dict(metrics, nonfinite=np.asarray(metrics["nonfinite"]) | (iterations >= 2))

    monkeypatch.setattr(trainer, "run_chunk", poisoned)
    with pytest.raises(NonFiniteLoss, match="iteration 2"):
        train(smoke(), out, trainer, resume=True)
    assert open(ckpt, "rb").read() == before
    assert [r["iteration"] for r in read_metrics(os.path.join(out, "metrics.jsonl"))] == [1]


def test_real_non_finite_updates_are_refused(tmp_path, trainer):
    # No monkeypatching: parameters of ~1e30 (what a huge learning rate leaves after one Adam
    # step) are finite, but the next iteration's forward pass overflows. The program itself
    # must skip that update and raise its flag; training stops there, keeping iteration 1's
    # checkpoint. (Resuming from such a state shares the session's compiled chunk; a config
    # with lr=1e30 would compile another.)
    out = str(tmp_path / "huge")
    train(smoke(), out, trainer, stop_after=1)
    ckpt = os.path.join(out, checkpoint.FILENAME)
    state, meta = checkpoint.load(ckpt, trainer.init(jax.random.PRNGKey(0)))
    huge = state.replace(params=jax.tree.map(lambda x: np.asarray(x) * np.float32(1e30) + np.float32(1e30), state.params))
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(huge.params))
    checkpoint.save(ckpt, huge, meta)
    before = open(ckpt, "rb").read()
    with pytest.raises(NonFiniteLoss, match="iteration 2"):
        train(smoke(), out, trainer, resume=True)
    assert open(ckpt, "rb").read() == before
    assert checkpoint.read_meta(out)["iteration"] == 1
    assert [r["iteration"] for r in read_metrics(os.path.join(out, "metrics.jsonl"))] == [1]


def test_checkpoint_of_another_shape_and_corrupt_files(tmp_path, trainer):
    out = str(tmp_path / "run")
    train(smoke(), out, trainer, stop_after=1)
    config, params = load_policy(out)
    assert config.model.preset == "tiny"
    template = trainer.init(jax.random.PRNGKey(0))
    # A model of another width: one parameter of a different shape is enough to be refused.
    leaves, treedef = jax.tree_util.tree_flatten(template)
    leaves[0] = np.zeros((*np.shape(leaves[0])[:-1], np.shape(leaves[0])[-1] + 1), np.asarray(leaves[0]).dtype)
    with pytest.raises(InputError, match="another model shape"):
        checkpoint.load(os.path.join(out, checkpoint.FILENAME), jax.tree_util.tree_unflatten(treedef, leaves))
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(InputError, match="not a separ-jax checkpoint, or the file is corrupt"):
        load_policy(str(bad))


def test_cli_refuses_to_overwrite_a_run_and_resume_needs_one(capsys, tmp_path):
    out = str(tmp_path / "run")
    assert main(["train", "--preset", "smoke", "--set", "iterations=1", "--set", "eval_episodes=0", "--out", out]) == 0
    capsys.readouterr()
    assert main(["train", "--preset", "smoke", "--out", out]) == 2
    assert "holds a run already" in capsys.readouterr().err
    assert main(["train", "--resume", "--out", str(tmp_path / "none")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_policy_and_expert_are_evaluated_on_the_same_instances(tmp_path, trainer):
    from separ_jax.evaluate import Instances, compare_with_expert

    train(smoke(), tmp_path / "e", trainer, stop_after=1)
    config, params = load_policy(str(tmp_path / "e"))
    report = compare_with_expert(config, params, Instances(steps=12, episodes=2, seed=3))
    assert set(report) >= {"greedy", "sampled", "expert", "fraction_of_expert", "instances"}
    for policy in ("greedy", "sampled", "expert"):
        assert {"throughput", "deliveries_per_step", "collisions", "blocked_per_agent_step",
                "ms_per_step"} <= set(report[policy])
        r = report[policy]
        agents, steps = report["instances"]["agents"], report["instances"]["steps"]
        assert r["blocked_per_agent_step"] == pytest.approx(r["collisions"] / (agents * steps))
    assert report["expert"]["collisions"] == 0  # PIBT is conflict-free by construction
    assert report["expert"]["throughput"] > 0
    assert report["fraction_of_expert"] == pytest.approx(report["greedy"]["throughput"] / report["expert"]["throughput"])


def test_cli_eval_of_a_checkpoint(capsys, tmp_path, trainer):
    import json

    out = str(tmp_path / "run")
    train(smoke(), out, trainer, stop_after=1)
    status = main(["eval", "--checkpoint", out, "--map", "warehouse_tiny", "--agents", "3", "--steps", "10", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert status == 0 and report["expert"]["collisions"] == 0
    assert report["instances"]["agents"] == 3 and report["instances"]["steps"] == 10
    assert main(["eval", "--checkpoint", str(tmp_path / "none"), "--map", "warehouse_tiny", "--agents", "3", "--steps", "10"]) == 2
    assert "no such checkpoint" in capsys.readouterr().err


def test_decoding_orders_are_permutations_and_priority_is_the_experts():
    from env.environment import Environment
    from env.map_specs import load_map
    from env.types import EnvConfig
    from experts import pibt
    from separ_jax.policy import decoding_order

    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=5))
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    experts = jax.vmap(pibt.init, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(1), 3), 5)
    for mode in ("index", "random", "priority"):
        order = np.asarray(decoding_order(mode, jax.random.PRNGKey(2), env.params, states, experts))
        assert order.shape == (3, 5) and all(sorted(row) == list(range(5)) for row in order)
    np.testing.assert_array_equal(decoding_order("index", None, env.params, states, experts)[0], np.arange(5))
    expected = jax.vmap(pibt.priority_order, in_axes=(None, 0, 0))(env.params, states, experts)
    np.testing.assert_array_equal(decoding_order("priority", None, env.params, states, experts), expected)


def test_training_flops_agree_with_xla_cost_analysis(monkeypatch):
    """The analytic update count (per agent-step, per epoch) against XLA's count of one loss
    gradient on a one-step rollout (XLA counts a loop body once, so T = 1 keeps it exact).
    XLA skips zero-padding taps and adds elementwise work: within [0.6, 1.5]. Counted on the
    convolution form of the CNN (``layers.xla_conv2d``, the model's arithmetic; the banded
    matmuls that compute it on CPU do ~3x the multiply-adds)."""
    from separ_jax.model import layers, make_config

    monkeypatch.setattr(layers, "conv2d", layers.xla_conv2d)
    from separ_jax.model.flops import training_flops_per_agent_step

    config = smoke("rollout_steps=1", "num_envs=2", "ppo.minibatches=1")
    trainer = Trainer(config)
    runner = trainer.init(jax.random.PRNGKey(0))
    _, traj = trainer.rollout(runner.params, trainer.env.params, trainer.tables, runner.policy, runner.key)
    b, n = config.num_envs, config.env.num_agents
    batch = (traj, runner.policy.policy.inner.carry, np.ones((1, b), np.float32), np.zeros((1, b, n), np.float32), None)
    grad = jax.value_and_grad(trainer.loss, has_aux=True)
    cost = jax.jit(grad).lower(runner.params, batch, 1.0).compile().cost_analysis()
    xla = (cost[0] if isinstance(cost, (list, tuple)) else cost)["flops"] / (b * n)
    ours = training_flops_per_agent_step(config.model.model_config(config.env.fov), n, 1, epochs=1)
    assert 0.6 <= xla / ours.update <= 1.5, (xla, ours.update)
    twice = training_flops_per_agent_step(config.model.model_config(config.env.fov), n, 1, epochs=2)
    assert twice.update == 2 * ours.update and twice.rollout == ours.rollout


def test_bare_separ_runs_the_training_demo(monkeypatch):
    from separ_jax.commands import train as train_command

    seen = []
    monkeypatch.setattr(train_command, "run", lambda args: seen.append(args) or 0)
    assert main([]) == 0
    assert len(seen) == 1 and seen[0].preset == "demo" and seen[0].out is None and not seen[0].set
