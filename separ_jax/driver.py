"""The training driver: chunks of compiled iterations, with logging, checkpoints and resume.

Run directory layout::

    DIR/config.toml         the resolved config (written once, atomically)
    DIR/metrics.jsonl       one JSON object per iteration
    DIR/checkpoint.msgpack  the whole training state at the last checkpoint (atomic)
    DIR/eval.json           the final greedy evaluation against the expert, if any

The driver runs ``config.chunk`` iterations per call of the jitted chunk, so each chunk length
compiles once; it checkpoints at the first chunk boundary at or after every
``checkpoint_every`` iterations and at the end. A run killed at any moment resumes from its last
checkpoint (``resume=True``) and continues exactly as if uninterrupted: the checkpoint holds the
parameters, optimiser state, environment and LSTM states and the PRNG key, and metrics lines
past the checkpoint are dropped. A non-finite loss stops the run with a message; the last good
checkpoint is kept (nothing after it is written).
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import numpy as np

from env.errors import InputError
from separ_jax import checkpoint
from separ_jax.config import TrainConfig, flatten, from_dict, to_toml
from separ_jax.progress import MetricsWriter, Progress


class NonFiniteLoss(RuntimeError):
    """Training met a non-finite loss or parameter; the last good checkpoint is intact."""


@dataclasses.dataclass
class RunResult:
    """What a finished (or stopped) run reports."""

    out_dir: str
    iterations: int
    seconds: float
    last_metrics: dict
    runner: object


def _same_run(a: TrainConfig, b: TrainConfig) -> bool:
    # The run length may grow, and the device count is an execution detail (checkpoints are
    # device-independent), so neither makes another run.
    fa, fb = flatten(a), flatten(b)
    for key in ("iterations", "devices"):
        fa.pop(key), fb.pop(key)
    return fa == fb


def _compiled_part(config: TrainConfig) -> TrainConfig:
    """``config`` without the fields only the driver reads (run length, checkpoint and evaluation
    cadence, the seed of the initial state): two configs equal here compile the same chunk."""
    return dataclasses.replace(config, iterations=1, checkpoint_every=1, eval_episodes=0, seed=0)


def run_training(config: TrainConfig, out_dir: str, resume: bool = False, log=print, progress_stream=None,
                 stop_after: int | None = None, trainer=None) -> RunResult:
    """Trains ``config`` into ``out_dir``.

    Args:
      resume: continue from ``out_dir``'s checkpoint (its config must match, but for
        ``iterations``, which may be raised to extend a run).
      stop_after: stop (with a checkpoint) once this many iterations are done — as if the run
        were killed after that checkpoint; used by tests of resume.
      trainer: a :class:`separ_jax.train.Trainer` to reuse (and its compiled chunk), built for
        a config that differs from ``config`` at most in what only the driver reads (see
        :func:`_compiled_part`); default: a new one.
    """
    from separ_jax.train import Trainer

    config_path = os.path.join(out_dir, "config.toml")
    ckpt_path = os.path.join(out_dir, checkpoint.FILENAME)
    if resume:
        if not os.path.exists(ckpt_path):
            raise InputError(f"{out_dir}: --resume but there is no checkpoint in this directory")
    elif os.path.exists(ckpt_path):
        raise InputError(f"{out_dir}: holds a run already (pass --resume to continue it, or another --out)")
    if trainer is None:
        trainer = Trainer(config)  # before anything is written: a bad map or device count fails here
    elif _compiled_part(trainer.config) != _compiled_part(config):
        raise ValueError("run_training: the trainer was built for another config")
    os.makedirs(out_dir, exist_ok=True)
    metrics = MetricsWriter(os.path.join(out_dir, "metrics.jsonl"))
    runner = trainer.init(jax.random.PRNGKey(config.seed))
    done = 0
    if resume:
        meta = checkpoint.read_meta(ckpt_path)
        ckpt_config = from_dict(meta["config"])
        if not _same_run(ckpt_config, config):
            raise InputError(f"{ckpt_path}: was written by a different config (compare {config_path})")
        runner, meta = checkpoint.load(ckpt_path, runner)
        done = int(meta["iteration"])
        metrics.truncate_after(done)
        log(f"resuming {out_dir} at iteration {done}/{config.iterations}")
    runner = trainer.place(runner)
    checkpoint.atomic_write_text(config_path, to_toml(config))

    total = config.iterations if stop_after is None else min(config.iterations, stop_after)
    agent_steps_per_it = config.num_envs * config.rollout_steps * config.env.num_agents
    progress = Progress(total, unit="it", stream=progress_stream, start=done)
    next_ckpt = (done // config.checkpoint_every + 1) * config.checkpoint_every
    t_start = time.perf_counter()
    last = {}
    while done < total:
        length = min(config.chunk, total - done)
        t0 = time.perf_counter()
        new_runner, chunk_metrics = trainer.run_chunk(runner, length)
        chunk_metrics = jax.device_get(chunk_metrics)
        seconds = time.perf_counter() - t0
        rows = []
        for i in range(length):
            row = {k: float(np.asarray(v[i])) for k, v in chunk_metrics.items()}
            row["iteration"] = done + i + 1
            row["agent_steps_per_s"] = agent_steps_per_it * length / seconds
            rows.append(row)
        bad = [r["iteration"] for r in rows if r["nonfinite"]]
        if bad:
            metrics.write([r for r in rows if r["iteration"] < bad[0]])
            raise NonFiniteLoss(
                f"non-finite loss or parameters at iteration {bad[0]}: training stopped; "
                f"the last good checkpoint ({ckpt_path if os.path.exists(ckpt_path) else 'none yet'}) is kept"
            )
        metrics.write(rows)
        runner, done, last = new_runner, done + length, rows[-1]
        if done >= next_ckpt or done >= total:
            checkpoint.save(ckpt_path, runner, {"iteration": done, "config": flatten(config)})
            next_ckpt = (done // config.checkpoint_every + 1) * config.checkpoint_every
        progress.update(done, f"throughput {last['throughput']:.3f} | agree {last['expert_agreement']:.2f} | "
                              f"bc {last['bc_loss']:.3f} | {last['agent_steps_per_s']:,.0f} agent-steps/s")
    return RunResult(out_dir=out_dir, iterations=done, seconds=time.perf_counter() - t_start, last_metrics=last, runner=runner)


def load_policy(path: str):
    """``(config, params)`` of a checkpoint file or run directory, shape-checked.

    The config comes back with ``devices = 1``: a policy trained data-parallel is evaluated on
    one device, also on a machine with fewer devices than it was trained on.
    """
    from separ_jax.train import Trainer

    ckpt = os.path.join(path, checkpoint.FILENAME) if os.path.isdir(path) else path
    meta = checkpoint.read_meta(ckpt)
    config = dataclasses.replace(from_dict(meta["config"]), devices=1)
    trainer = Trainer(config)
    template = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))  # shapes only: nothing is computed
    runner, meta = checkpoint.load(ckpt, template)
    return config, runner.params
