"""Multi-host data-parallel training (SPEC §7, :mod:`separ_jax.multihost`).

The slow tests start two ``separ train`` processes on this machine (coordinator on 127.0.0.1,
one CPU device each, gloo collectives) — exactly the commands a user runs on two hosts — and
compare what process 0 wrote with the one-process run of the same config on 2 forced CPU devices
(parameters to the tolerance of ``tests/test_parallel.py``, which checks that run against one
device; integer state exactly). The one-device run is no reference here: on the smoke preset one
near-zero bias (|b| < 1e-6) already differs by 6e-3 of itself between 1 and 2 devices, in one
process as in two. Process 1 gets another ``--out``, which must stay untouched: only
process 0 writes. The first launch trains 1 iteration, the second resumes the run to 2 (process
0 reads the checkpoint and hands it to process 1). Each launch compiles the sharded chunk in
both processes at once: minutes on a 2-core machine, hence ``slow``; a hang is killed at the
timeout and fails the test.

The fast tests check the flags (one line naming the flag, exit status 2, nothing joined or
written) and the ``devices`` rule, in this process, without starting a distributed run.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import socket
import subprocess
import sys
import textwrap

import pytest

from env.errors import InputError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAUNCH_TIMEOUT_S = 900  # per launch of both processes; a hang fails the test here
SMOKE = ["--preset", "smoke", "--set", "eval_episodes=0"]


def _gloo_missing() -> str | None:
    """Why this jaxlib cannot join CPU processes, or None."""
    import jax

    try:
        jax.config.jax_cpu_collectives_implementation  # noqa: B018 (the option exists)
    except AttributeError:
        return "this jax has no jax_cpu_collectives_implementation option"
    import jaxlib._jax as xla_ext

    if not hasattr(xla_ext, "make_gloo_tcp_collectives"):
        return "this jaxlib was built without gloo CPU collectives"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _child_env() -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    # One CPU device per process: no forced host devices from the caller's XLA_FLAGS.
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
    env["XLA_FLAGS"] = " ".join(flags)
    return env


def _launch(tmp: str, name: str, argv: list[str], outs: tuple[str, str]) -> list[dict]:
    """Runs ``separ train ARGV`` as processes 0 and 1 of 2 (``--out outs[i]``); returns their
    ``{"rc", "stdout", "stderr"}``. Kills both and fails on a hang."""
    coordinator = f"127.0.0.1:{_free_port()}"
    procs, files = [], []
    for i in (0, 1):
        out, err = (open(os.path.join(tmp, f"{name}-{i}.{s}"), "w+") for s in ("out", "err"))
        files.append((out, err))
        cmd = [sys.executable, "-m", "separ_jax.cli", "train", *argv, "--out", outs[i],
               "--coordinator", coordinator, "--num-processes", "2", "--process-id", str(i)]
        procs.append(subprocess.Popen(cmd, cwd=REPO, env=_child_env(), stdout=out, stderr=err))
    try:
        for p in procs:
            p.wait(timeout=LAUNCH_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()
    results = []
    for p, (out, err) in zip(procs, files):
        out.seek(0), err.seek(0)
        results.append({"rc": p.returncode, "stdout": out.read(), "stderr": err.read()})
        out.close(), err.close()
    for i, r in enumerate(results):
        if r["rc"] != 0:
            tail = "\n".join(l for l in r["stderr"].splitlines() if not l.startswith(("W0000", "I0000")))[-3000:]
            what = "was killed after the timeout (a hang)" if r["rc"] < 0 else f"exited with status {r['rc']}"
            if "gloo" in tail.lower() and ("unimplemented" in tail.lower() or "not available" in tail.lower()):
                pytest.skip(f"gloo CPU collectives unavailable in this jaxlib: {tail.splitlines()[-1]}")
            pytest.fail(f"{name}: process {i} {what}:\n{tail}")
    return results


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory):
    reason = _gloo_missing()
    if reason:
        pytest.skip(reason)
    tmp = str(tmp_path_factory.mktemp("multihost"))
    outs = (os.path.join(tmp, "run"), os.path.join(tmp, "process1-out"))
    first = _launch(tmp, "fresh", [*SMOKE, "--set", "iterations=1"], outs)
    shutil.copy(os.path.join(outs[0], "checkpoint.msgpack"), os.path.join(tmp, "iteration1.msgpack"))
    resumed = _launch(tmp, "resume", ["--resume", "--set", "iterations=2"], outs)
    return {"tmp": tmp, "run": outs[0], "process1_out": outs[1], "fresh": first, "resume": resumed}


# The one-process reference: the same config on 2 forced CPU devices (XLA's device count is
# fixed when jax starts, hence a subprocess), through the same driver. tests/test_parallel.py
# checks that such a run equals the one-device run; here the two processes must equal it.
REFERENCE = textwrap.dedent(r"""
    import os, sys
    from separ_jax.config import resolve_config
    from separ_jax.driver import run_training
    from separ_jax.train import Trainer

    trainer, quiet = None, open(os.devnull, "w")
    for it in (1, 2):
        config = resolve_config("smoke", None, ["eval_episodes=0", "devices=2", f"iterations={it}"])
        trainer = trainer or Trainer(config)  # one compile for both runs
        run_training(config, os.path.join(sys.argv[1], f"it{it}"), log=lambda *_: None, progress_stream=quiet,
                     trainer=trainer)
""")


@pytest.fixture(scope="module")
def one_process_run(tmp_path_factory):
    tmp = str(tmp_path_factory.mktemp("one-process"))
    env = dict(_child_env(), XLA_FLAGS=(_child_env()["XLA_FLAGS"] + " --xla_force_host_platform_device_count=2").strip())
    proc = subprocess.run([sys.executable, "-c", REFERENCE, tmp], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=LAUNCH_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {it: os.path.join(tmp, f"it{it}") for it in (1, 2)}


@functools.cache
def _template():
    """The shapes of the smoke preset's training state (to read checkpoints with)."""
    import jax

    from separ_jax.config import resolve_config
    from separ_jax.train import Trainer

    return jax.eval_shape(Trainer(resolve_config("smoke", None, ["eval_episodes=0"])).init, jax.random.PRNGKey(0))


def _load(path: str):
    from separ_jax import checkpoint

    if os.path.isdir(path):
        path = os.path.join(path, checkpoint.FILENAME)
    return checkpoint.load(path, _template())


def _max_rel(params_a, params_b) -> float:  # as tests/test_parallel.py: max |a - b| / max |a| over the leaves
    import jax
    import numpy as np

    pairs = zip(*(jax.tree.leaves(jax.device_get(p)) for p in (params_a, params_b)))
    return max(float(np.max(np.abs(a - b)) / (np.max(np.abs(a)) + 1e-12)) for a, b in pairs)


def _assert_like(ref, got):
    """Parameters to test_parallel.py's tolerance; every integer and boolean leaf of the state
    (environment states, PRNG key, counters: the trajectories) exactly."""
    import jax
    import numpy as np

    assert _max_rel(ref.params, got.params) < 1e-4
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(ref)[0], jax.tree.leaves(got)):
        if not np.issubdtype(np.asarray(a).dtype, np.floating):
            assert np.array_equal(a, b), jax.tree_util.keystr(path)


@pytest.mark.slow
def test_two_processes_train_like_one(two_process_run, one_process_run):
    ref, _ = _load(one_process_run[1])
    got, meta = _load(os.path.join(two_process_run["tmp"], "iteration1.msgpack"))
    assert meta["iteration"] == 1 and meta["config"]["devices"] == 0  # every device of both processes
    # The environment batch, split across the processes, was gathered whole into the checkpoint.
    _assert_like(ref, got)


@pytest.mark.slow
def test_a_multi_host_run_resumes_like_an_uninterrupted_one(two_process_run, one_process_run):
    from separ_jax.progress import read_metrics

    ref, _ = _load(one_process_run[2])
    got, meta = _load(two_process_run["run"])
    assert meta["iteration"] == 2
    _assert_like(ref, got)
    rows = read_metrics(os.path.join(two_process_run["run"], "metrics.jsonl"))
    ref_rows = read_metrics(os.path.join(one_process_run[2], "metrics.jsonl"))
    assert [r["iteration"] for r in rows] == [1, 2]
    for a, b in zip(ref_rows, rows):
        assert a.keys() == b.keys()
        for k in a.keys() - {"agent_steps_per_s"}:  # a timing
            assert b[k] == pytest.approx(a[k], rel=1e-3, abs=1e-4), k


@pytest.mark.slow
def test_only_process_0_writes(two_process_run):
    r = two_process_run
    assert not os.path.exists(r["process1_out"])  # process 1's --out is never touched
    assert sorted(os.listdir(r["run"])) == [".separ-run", "checkpoint.msgpack", "config.toml", "metrics.jsonl"]
    for launch, iterations in (("fresh", 1), ("resume", 2)):
        p0, p1 = r[launch]
        assert json.loads(p0["stdout"].strip().splitlines()[-1])["iterations"] == iterations
        assert p1["stdout"] == ""  # the summary comes from process 0 alone
        assert "process 1 of 2: training with process 0" in p1["stderr"]
    assert "resuming" in r["resume"][0]["stderr"]


# ----------------------------------------------------------------------------- fast checks
BAD_FLAGS = [
    (["--coordinator", "127.0.0.1:1234"], "--num-processes: missing"),
    (["--num-processes", "2", "--process-id", "0"], "--coordinator: missing"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2"], "--process-id: missing"),
    (["--coordinator", "127.0.0.1", "--num-processes", "2", "--process-id", "0"], "--coordinator: must be HOST:PORT"),
    (["--coordinator", "127.0.0.1:0", "--num-processes", "2", "--process-id", "0"], "--coordinator: must be HOST:PORT"),
    (["--coordinator", "127.0.0.1:70000", "--num-processes", "2", "--process-id", "0"], "--coordinator: must be HOST:PORT"),
    (["--coordinator", "a b:1", "--num-processes", "2", "--process-id", "0"], "--coordinator: must be HOST:PORT"),
    (["--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"], "--num-processes: must be an integer in 1..65536"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "--process-id: must be an integer in 0..1"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "-1"], "--process-id: must be an integer in 0..1"),
    (["--coordinator", "h:1", "--num-processes", "two", "--process-id", "0"], "argument --num-processes: invalid int value"),
]


@pytest.mark.parametrize("flags,message", BAD_FLAGS)
def test_bad_host_flags_are_one_line_naming_the_flag(tmp_path, capsys, flags, message):
    from jax._src import distributed

    from separ_jax.cli import main

    out = tmp_path / "run"
    assert main(["train", "--preset", "smoke", "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("separ: error: ") and message in err, err
    assert not out.exists()
    assert distributed.global_state.client is None  # nothing was joined


def test_print_config_with_host_flags_joins_nothing(capsys):
    from jax._src import distributed

    from separ_jax.cli import main

    argv = ["train", "--preset", "smoke", "--print-config", "--coordinator", "127.0.0.1:1", "--num-processes", "2",
            "--process-id", "1"]
    assert main(argv) == 0
    assert "num_envs = 2" in capsys.readouterr().out
    assert distributed.global_state.client is None


def test_the_devices_rule_across_processes():
    import jax

    from separ_jax import multihost

    total = jax.device_count()
    assert multihost.data_parallel_devices(1) == 0  # the default (no sharding) means every device
    assert multihost.data_parallel_devices(0) == 0
    if total > 1:
        assert multihost.data_parallel_devices(total) == total
    with pytest.raises(InputError, match=f"devices={total + 1}: .* must be 0"):
        multihost.data_parallel_devices(total + 1)


def test_one_process_helpers_are_plain_calls():
    import numpy as np

    from separ_jax import multihost

    assert not multihost.active() and multihost.is_writer()
    tree = {"a": np.arange(3)}
    assert multihost.share(tree) is tree and multihost.to_host(tree, None) is tree
    assert multihost.share_json({"x": 1}) == {"x": 1}
    assert multihost.on_writer(lambda: 7) == 7 and multihost.everywhere(lambda: 8) == 8
    with pytest.raises(InputError, match="nope"):
        multihost.on_writer(lambda: (_ for _ in ()).throw(InputError("nope")))
