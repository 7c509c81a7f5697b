"""Data-parallel training (SPEC §7) on 2 forced CPU devices, against the single-device run.

XLA's device count is fixed when jax starts, so the checks run in a subprocess started with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from env.errors import InputError
from separ_jax import parallel

SCRIPT = textwrap.dedent(r"""
    import json, os, sys
    import jax, numpy as np
    from separ_jax.config import resolve_config
    from separ_jax.driver import run_training
    from separ_jax.progress import read_metrics
    from separ_jax.train import Trainer

    def max_rel(params_a, params_b):  # largest |a - b| / max|a| over the parameter leaves
        pairs = zip(*(jax.tree.leaves(jax.device_get(p)) for p in (params_a, params_b)))
        return max(float(np.max(np.abs(a - b)) / (np.max(np.abs(a)) + 1e-12)) for a, b in pairs)

    out = {"devices": len(jax.devices())}
    base = ["chunk=1", "num_envs=4", "ppo.minibatches=2", "eval_episodes=0", "checkpoint_every=1"]
    runs = {}
    for d in (1, 2):
        trainer = Trainer(resolve_config("smoke", None, base + [f"devices={d}"]))  # shared with run_training below
        runner = trainer.place(trainer.init(jax.random.PRNGKey(0)))
        rows = []
        for _ in range(3):
            runner, m = trainer.run_chunk(runner, 1)
            rows.append({k: float(v[0]) for k, v in m.items()})
        runs[d] = (trainer, runner, rows)
    trainer, runner, _ = runs[2]
    positions = runner.policy.env.positions
    out["env_spec"] = str(positions.sharding.spec)
    out["env_shard_rows"] = sorted(s.data.shape[0] for s in positions.addressable_shards)
    out["params_replicated"] = all(x.sharding.is_fully_replicated for x in jax.tree.leaves(runner.params))
    out["compiles"] = trainer._chunk._cache_size()
    out["param_max_rel"] = max_rel(runs[1][1].params, runs[2][1].params)
    out["metrics"] = [runs[1][2], runs[2][2]]

    # A run checkpointed on 2 devices resumes on 1 (checkpoints are device-independent).
    tmp = sys.argv[1]
    quiet = lambda *_: None
    devnull = open(os.devnull, "w")
    cfg = lambda d: resolve_config("smoke", None, base + ["iterations=3", f"devices={d}"])
    straight = run_training(cfg(1), os.path.join(tmp, "straight"), log=quiet, progress_stream=devnull, trainer=runs[1][0])
    run_training(cfg(2), os.path.join(tmp, "split"), log=quiet, progress_stream=devnull, stop_after=2, trainer=runs[2][0])
    resumed = run_training(cfg(1), os.path.join(tmp, "split"), resume=True, log=quiet, progress_stream=devnull, trainer=runs[1][0])
    out["resume_param_max_rel"] = max_rel(straight.runner.params, resumed.runner.params)
    out["resume_iterations"] = [r["iteration"] for r in read_metrics(os.path.join(tmp, "split", "metrics.jsonl"))]
    run_training(resolve_config("smoke", None, base + ["iterations=1", "devices=2"]), os.path.join(tmp, "two"),
                 log=quiet, progress_stream=devnull, trainer=runs[2][0])
    print("RESULT " + json.dumps(out))
""")


@pytest.fixture(scope="module")
def two_device_run(tmp_path_factory):
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    tmp = str(tmp_path_factory.mktemp("parallel"))
    proc = subprocess.run([sys.executable, "-c", SCRIPT, tmp], env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT "))
    return json.loads(line[len("RESULT "):]) | {"tmp": tmp}


def test_the_env_batch_is_split_and_parameters_replicated(two_device_run):
    r = two_device_run
    assert r["devices"] == 2
    assert r["env_spec"] == "PartitionSpec('data',)"
    assert r["env_shard_rows"] == [2, 2]  # 4 envs, 2 per device
    assert r["params_replicated"]


def test_the_sharded_chunk_compiles_once(two_device_run):
    assert two_device_run["compiles"] == 1


def test_two_devices_train_like_one(two_device_run):
    # Same keys, same program: equal up to the order of float reductions.
    assert two_device_run["param_max_rel"] < 1e-4
    one, two = two_device_run["metrics"]
    for a, b in zip(one, two):
        assert a.keys() == b.keys()
        for k in a:
            assert b[k] == pytest.approx(a[k], rel=1e-3, abs=1e-4), k


def test_a_two_device_checkpoint_resumes_on_one(two_device_run):
    assert two_device_run["resume_iterations"] == [1, 2, 3]
    assert two_device_run["resume_param_max_rel"] < 1e-4


def test_device_count_errors_are_one_line_and_write_nothing(tmp_path):
    from separ_jax.config import resolve_config
    from separ_jax.driver import run_training

    with pytest.raises(InputError, match="only 1 cpu device"):
        parallel.resolve_devices(4, 8)
    assert len(parallel.resolve_devices(0, 8)) == 1  # 0 = every device (one in this process)
    out = tmp_path / "run"
    with pytest.raises(InputError, match="devices=2 but only 1"):
        run_training(resolve_config("smoke", None, ["devices=2"]), str(out), log=lambda *_: None)
    assert not out.exists()


def test_a_two_device_policy_evaluates_on_one_device(two_device_run):
    from separ_jax.policy_io import load_policy
    from separ_jax.evaluate import Instances, compare_with_expert

    config, params = load_policy(os.path.join(two_device_run["tmp"], "two"))
    assert config.devices == 1 and config.num_envs == 4
    report = compare_with_expert(config, params, Instances(steps=8, episodes=2))
    assert report["expert"]["collisions"] == 0 and 0 <= report["greedy"]["throughput"]
