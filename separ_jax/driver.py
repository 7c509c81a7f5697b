"""The training driver: chunks of compiled iterations, with logging, checkpoints and resume.

Run directory layout::

    DIR/.separ-run          the marker: this directory is a separ run (JSON, written first, atomically)
    DIR/config.toml         the resolved config (atomic)
    DIR/metrics.jsonl       one JSON object per iteration
    DIR/checkpoint.msgpack  the whole training state at the last checkpoint (atomic)
    DIR/eval.json           the final greedy evaluation against the expert, if any

In a multi-host run (:mod:`separ_jax.multihost`) only process 0 reads and writes the run
directory; the other processes take its decisions and its starting state, and join the gather
of the state at each checkpoint.

The driver runs ``config.chunk`` iterations per call of the jitted chunk, so each chunk length
compiles once (with ``env.map = generated:FAMILY`` each chunk on its own generated map, seeded by
the run's seed and the chunk's first iteration: :mod:`separ_jax.train`); it checkpoints at the first chunk boundary at or after every
``checkpoint_every`` iterations and at the end. A run killed at any moment resumes from its last
checkpoint (``resume=True``) and continues exactly as if uninterrupted: the checkpoint holds the
parameters, optimiser state, environment and LSTM states and the PRNG key, and metrics lines
past the checkpoint are dropped (a run killed before its first checkpoint resumes from
iteration 0 with an empty metrics file). A non-finite loss stops the run with a message; the
last good checkpoint is kept (nothing after it is written).

What the driver refuses, each as one :class:`env.errors.InputError` line raised before anything
is written or changed (:func:`plan_run` does every check; only then the first write):

* an ``out_dir`` that is a file, lies under a file, or is not writable;
* a non-empty ``out_dir`` that is not a separ run directory. A run directory is recognised by
  its marker :data:`MARKER` (``{"format": "separ-jax-run-v1", "created": ...}``), or, for run
  directories written before the marker existed, by a ``checkpoint.msgpack`` of our format;
  a user's directory holding files that happen to be called ``config.toml`` is neither, and is
  never written to, not even with ``force``;
* a fresh run (neither ``resume`` nor ``force``) into an existing run directory, with or without
  a checkpoint: the choice is to refuse and say to pass ``--resume`` (continue it) or
  ``--force`` (start it over), never to guess which was meant;
* ``resume`` of a directory that is not a run directory, of a checkpoint whose metadata is not
  ours (no ``config`` object, no iteration) or whose config differs from ``config`` (but for
  ``iterations`` and ``devices``), and ``resume`` with ``iterations`` below the checkpoint's
  (a run can be extended, not shortened);
* ``resume`` together with ``force``.

``force`` starts an existing run directory over: it removes only the files a run writes
(:data:`RUN_FILES`: config.toml, metrics.jsonl, checkpoint.msgpack, eval.json), rewrites the
marker, and leaves every other file alone. On a missing or empty directory it is a plain fresh
run; on a non-empty directory that is not a run directory it is refused like a fresh run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import numpy as np

from env import mazegen
from env.errors import InputError
from separ_jax import checkpoint, multihost, policy_io
from separ_jax.config import TrainConfig, flatten, to_toml
from separ_jax.progress import MetricsWriter, Progress, read_metrics

MARKER = ".separ-run"
MARKER_FORMAT = "separ-jax-run-v1"
CONFIG_FILE = "config.toml"
METRICS_FILE = "metrics.jsonl"
EVAL_FILE = "eval.json"
# The files a run writes, besides the marker: the only ones ``force`` removes.
RUN_FILES = (checkpoint.FILENAME, EVAL_FILE, METRICS_FILE, CONFIG_FILE)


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
    return dataclasses.replace(config, iterations=1, checkpoint_every=1, eval_episodes=0, seed=0, init_from="")


@dataclasses.dataclass(frozen=True)
class RunDir:
    """What an output directory is, as :func:`inspect_run_dir` found it.

    Attributes:
      path: the directory as given.
      state: ``new`` (missing or empty), ``run`` (holds our marker), ``legacy`` (no marker but a
        checkpoint of ours: a run directory written before the marker existed) or ``foreign``
        (anything else that is not empty: never written to).
      has_checkpoint: ``checkpoint.msgpack`` exists in it.
      to_create: the directories a fresh run must create, outermost first (empty if it exists).
    """

    path: str
    state: str
    has_checkpoint: bool
    to_create: tuple[str, ...] = ()

    @property
    def is_run(self) -> bool:
        return self.state in ("run", "legacy")


def _read_marker(path: str) -> bool:
    """Whether ``path`` is a marker of ours (a JSON object with our format)."""
    try:
        with open(path, "rb") as f:
            data = json.loads(f.read().decode("utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("format") == MARKER_FORMAT


def inspect_run_dir(out_dir: str) -> RunDir:
    """Classifies ``out_dir`` (reads only; writes nothing).

    Raises InputError when ``out_dir`` exists and is not a directory, lies under a file, cannot
    be listed, or (it or the nearest existing directory above it) is not writable: all failures
    that would otherwise come as FileExistsError / NotADirectoryError / PermissionError half-way
    through writing the run.
    """
    path = os.path.abspath(out_dir)
    if os.path.lexists(path) and not os.path.isdir(path):
        raise InputError(f"{out_dir}: exists and is not a directory (choose another --out)")
    probe, to_create = path, []
    while not os.path.lexists(probe):
        to_create.append(probe)
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):  # a file (or a dangling link) somewhere above out_dir
        raise InputError(f"{out_dir}: cannot create it: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        where = "the directory" if probe == path else f"cannot create it: {probe}"
        raise InputError(f"{out_dir}: {where} is not writable (permission denied)")
    if to_create:
        return RunDir(out_dir, "new", False, tuple(reversed(to_create)))
    try:
        entries = set(os.listdir(path))
    except OSError as e:
        raise InputError(f"{out_dir}: cannot list the directory ({e.strerror})") from None
    has_ckpt = checkpoint.FILENAME in entries
    if not entries:
        return RunDir(out_dir, "new", False)
    if MARKER in entries and _read_marker(os.path.join(path, MARKER)):
        return RunDir(out_dir, "run", has_ckpt)
    if MARKER not in entries and has_ckpt:
        try:
            checkpoint.read_meta(os.path.join(path, checkpoint.FILENAME))
            return RunDir(out_dir, "legacy", True)
        except InputError:
            pass  # not our checkpoint: not our directory
    return RunDir(out_dir, "foreign", has_ckpt)


def _checkpoint_iteration(meta: dict, path: str) -> int:
    it = meta.get("iteration")
    if not isinstance(it, int) or isinstance(it, bool) or it < 0:
        raise InputError(f"{path}: the checkpoint's metadata has no valid iteration (got {it!r}): not a separ-jax training checkpoint")
    return it


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """What :func:`run_training` will do, decided by :func:`plan_run` before any write.

    Attributes:
      run_dir: the output directory as inspected. resume / force: as asked.
      done: iterations already done (the checkpoint's; 0 for a fresh run, and for a resume of a
        run killed before its first checkpoint, which starts clean).
    """

    run_dir: RunDir
    resume: bool
    force: bool
    done: int


def plan_run(config: TrainConfig, out_dir: str, resume: bool = False, force: bool = False) -> RunPlan:
    """Checks that ``config`` may train into ``out_dir`` (see the module docstring for every
    refusal) and reads the checkpoint's metadata on resume; reads only, writes nothing."""
    if resume and force:
        raise InputError("--resume and --force exclude each other (--resume continues the run, --force starts it over)")
    run_dir = inspect_run_dir(out_dir)
    if run_dir.state == "foreign":
        raise InputError(f"{out_dir}: is not empty and not a separ run directory (no {MARKER} marker): "
                         f"nothing is written into it (choose another --out)")
    if not resume:
        if run_dir.is_run and not force:
            raise InputError(f"{out_dir}: holds a run already (pass --resume to continue it, --force to start it over, "
                             f"or another --out)")
        _check_init_from(config)
        return RunPlan(run_dir, False, force, 0)
    if not run_dir.is_run:
        raise InputError(f"{out_dir}: --resume but this is not a run directory (no {MARKER} marker, no checkpoint)")
    if not run_dir.has_checkpoint:
        _check_init_from(config)
        return RunPlan(run_dir, True, False, 0)  # killed before its first checkpoint: start clean
    ckpt_path = os.path.join(out_dir, checkpoint.FILENAME)
    meta = checkpoint.read_meta(ckpt_path)
    ckpt_config = policy_io.config_of(meta, ckpt_path)
    done = _checkpoint_iteration(meta, ckpt_path)
    if not _same_run(ckpt_config, config):
        raise InputError(f"{ckpt_path}: was written by a different config (compare {os.path.join(out_dir, CONFIG_FILE)})")
    if config.iterations < done:
        raise InputError(f"{ckpt_path}: the run is at iteration {done}, iterations={config.iterations} is below it "
                         f"(a resumed run can be extended, not shortened)")
    return RunPlan(run_dir, True, False, done)


def _begin(plan: RunPlan) -> None:
    """The first writes: create the directory and the marker (atomically), and for ``force``
    remove the previous run's files. A failure here undoes the directories it created."""
    out_dir = plan.run_dir.path
    marker = os.path.join(out_dir, MARKER)
    if plan.run_dir.state == "run" and not plan.force:
        return  # resuming one of ours: the marker is there
    created = []
    try:
        for d in plan.run_dir.to_create:
            os.mkdir(d)
            created.append(d)
        body = {"format": MARKER_FORMAT, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        checkpoint.atomic_write_text(marker, json.dumps(body, sort_keys=True) + "\n")
        if plan.force:
            # The checkpoint first: a kill part-way leaves a run directory without a checkpoint,
            # which --resume starts clean and --force starts over; never old state beside new.
            for name in RUN_FILES:
                target = os.path.join(out_dir, name)
                if os.path.isfile(target) or os.path.islink(target):
                    os.unlink(target)
    except OSError as e:
        for d in reversed(created):
            try:
                os.rmdir(d)
            except OSError:
                pass
        raise InputError(f"{out_dir}: cannot write the run directory ({e.strerror or e})") from None


def run_training(config: TrainConfig, out_dir: str, resume: bool = False, log=print, progress_stream=None,
                 stop_after: int | None = None, trainer=None, force: bool = False, on_start=None) -> RunResult:
    """Trains ``config`` into ``out_dir``.

    Every check (:func:`plan_run`: the directory, the checkpoint's metadata, the config against
    it; then building the trainer and loading the checkpoint's arrays) comes before the first
    write, so a refused run writes and changes nothing.

    Args:
      resume: continue from ``out_dir``'s checkpoint (its config must match, but for
        ``iterations``, which may be raised to extend a run, never lowered below the
        checkpoint's). A run directory without a checkpoint yet starts clean (its metrics are
        emptied), since nothing before iteration 0 can be continued.
      force: start the run directory ``out_dir`` over (see the module docstring).
      stop_after: stop (with a checkpoint) once this many iterations are done — as if the run
        were killed after that checkpoint; used by tests of resume.
      trainer: a :class:`separ_jax.train.Trainer` to reuse (and its compiled chunk), built for
        a config that differs from ``config`` at most in what only the driver reads (see
        :func:`_compiled_part`); default: a new one.
      on_start: called once every check has passed and the run directory is marked, before
        training (the CLI prints its banner there, so a refusal stays one line).
    """
    from separ_jax.train import Trainer

    # Multi-host (separ_jax.multihost): process 0 alone reads and writes out_dir; a refusal there
    # stops every process, and the others start from its state. On one process these are plain calls.
    writer = multihost.is_writer()
    plan = multihost.on_writer(lambda: plan_run(config, out_dir, resume=resume, force=force))  # None off process 0
    config_path = os.path.join(out_dir, CONFIG_FILE)
    ckpt_path = os.path.join(out_dir, checkpoint.FILENAME)
    if trainer is None:
        # before anything is written: a bad map or device count fails here
        trainer = multihost.everywhere(lambda: Trainer(config))
    elif _compiled_part(trainer.config) != _compiled_part(config):
        raise ValueError("run_training: the trainer was built for another config")
    runner = trainer.init(jax.random.PRNGKey(config.seed))

    def start():  # on process 0: shapes checked before anything is written
        if resume and plan.run_dir.has_checkpoint:
            return _load_runner(ckpt_path, runner), plan.done
        if config.init_from:  # a fresh start from a trained network (a curriculum stage)
            return _init_from(config, runner), plan.done
        return runner, plan.done

    started = multihost.on_writer(start)  # every process calls it; None off process 0
    runner, done = multihost.share(started if writer else (runner, 0))
    done = int(done)
    runner = trainer.place(runner)

    multihost.on_writer(lambda: _begin(plan))  # process 0 writes; its failure stops every process
    if on_start is not None:
        on_start()
    metrics = MetricsWriter(os.path.join(out_dir, METRICS_FILE)) if writer else None  # multi-host: process 0 only
    last = {}
    if resume and writer:
        metrics.truncate_after(done)  # done = 0 without a checkpoint: an empty file, never appended to
        rows = read_metrics(metrics.path) if os.path.exists(metrics.path) else []
        if rows and rows[-1].get("iteration") == done:
            last = rows[-1]  # a resume with nothing left to do still reports the run's last row
        log(f"resuming {out_dir} at iteration {done}/{config.iterations}")
    multihost.on_writer(lambda: checkpoint.atomic_write_text(config_path, to_toml(config)))

    total = config.iterations if stop_after is None else min(config.iterations, stop_after)
    agent_steps_per_it = config.num_envs * config.rollout_steps * config.env.num_agents
    progress = Progress(total, unit="it", stream=progress_stream, start=done)
    next_ckpt = (done // config.checkpoint_every + 1) * config.checkpoint_every
    t_start = time.perf_counter()
    while done < total:
        length = min(config.chunk, total - done)
        t0 = time.perf_counter()
        # A map stream (env.map = generated:FAMILY, separ_jax.train) trains each chunk on the map
        # of the run's seed and the chunk's first iteration: a resumed run meets the same maps.
        stream = {} if getattr(trainer, "map_stream", None) is None else {"map_seed": mazegen.stream_seed(config.seed, done)}
        new_runner, chunk_metrics = trainer.run_chunk(runner, length, **stream)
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
            if writer:
                metrics.write([r for r in rows if r["iteration"] < bad[0]])
            raise NonFiniteLoss(
                f"non-finite loss or parameters at iteration {bad[0]}: training stopped; "
                f"the last good checkpoint ({ckpt_path if os.path.exists(ckpt_path) else 'none yet'}) is kept"
            )
        if writer:
            metrics.write(rows)
        runner, done, last = new_runner, done + length, rows[-1]
        if done >= next_ckpt or done >= total:
            state = multihost.to_host(runner, trainer.mesh)  # multi-host: every process joins the gather
            meta = {"iteration": done, "config": flatten(config)}
            multihost.on_writer(lambda: checkpoint.save(ckpt_path, state, meta))  # process 0 writes
            next_ckpt = (done // config.checkpoint_every + 1) * config.checkpoint_every
        progress.update(done, f"throughput {last['throughput']:.3f} | agree {last['expert_agreement']:.2f} | "
                              f"bc {last['bc_loss']:.3f} | {last['agent_steps_per_s']:,.0f} agent-steps/s")
    return RunResult(out_dir=out_dir, iterations=done, seconds=time.perf_counter() - t_start, last_metrics=last, runner=runner)


# The config fields that make two networks interchangeable (init_from checks them).
_MODEL_KEYS_PREFIX = "model."


def _load_runner(path: str, runner):
    """The training state in checkpoint ``path``, shaped like ``runner``.

    A checkpoint whose rollout streams hold the SePar policy's state alone (written when the
    PIBT-family teachers lived inside the policy: its tie-breaks were the labels' tie-breaks)
    loads too: the teacher's state is those same tie-breaks, so the run continues exactly.
    """
    from separ_jax.policy import LabelledState

    try:
        return checkpoint.load(path, runner)[0]
    except InputError as error:
        streams = (runner.policy.policy, runner.expert.policy)
        if not all(isinstance(s, LabelledState) and isinstance(s.teacher, type(s.inner.expert)) for s in streams):
            raise
        inner_only = lambda r: r.replace(policy=r.policy.replace(policy=r.policy.policy.inner),
                                         expert=r.expert.replace(policy=r.expert.policy.inner))
        try:
            old = checkpoint.load(path, inner_only(runner))[0]
        except InputError:
            raise error from None
        labelled = lambda stream: stream.replace(policy=LabelledState(inner=stream.policy, teacher=stream.policy.expert))
        return old.replace(policy=labelled(old.policy), expert=labelled(old.expert))


def _check_init_from(config: TrainConfig) -> None:
    """Reads only metadata: ``config.init_from`` (if set) is a policy whose model equals
    ``config``'s (``model.*`` except the computation knobs ``decoding`` and ``remat``,
    ``env.fov``, ``ppo.value_norm``), else one InputError line: its arrays would not fit or
    would mean something else. The arrays' shapes are checked when
    :func:`_init_from` loads them."""
    if not config.init_from:
        return
    try:
        ckpt = policy_io.policy_file(config.init_from)
        source = policy_io.config_of(checkpoint.read_meta(ckpt), ckpt)
    except InputError as e:
        raise InputError(f"init_from: {e}") from None
    mine, theirs = flatten(config), flatten(source)
    # model.decoding and model.remat change how the network is computed, never its parameters.
    keys = [k for k in mine if k.startswith(_MODEL_KEYS_PREFIX)
            and k not in ("model.decoding", "model.remat")] + ["env.fov", "ppo.value_norm"]
    differ = [f"{k} = {theirs.get(k)!r} there, {mine[k]!r} here" for k in keys if theirs.get(k) != mine[k]]
    if differ:
        raise InputError(f"init_from {config.init_from}: another network ({'; '.join(differ)})")


def _init_from(config: TrainConfig, runner):
    """``runner`` with the network (parameters, value moments) of ``config.init_from``
    (checked by :func:`_check_init_from`; a fresh optimiser, environments and key)."""
    _check_init_from(config)
    _, tree, _ = policy_io.read_policy(config.init_from)
    params = jax.tree.map(lambda x: np.asarray(x), tree["params"])
    return runner.replace(params=params, value_stats=tree["value_stats"])
