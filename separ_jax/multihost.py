"""Multi-host data-parallel training (SPEC §7): one process per host, one program over all hosts.

``separ train --coordinator HOST:PORT --num-processes P --process-id I`` starts process ``I`` of
``P`` (process 0 also serves the coordination service at ``HOST:PORT``). Each process calls
:func:`initialize` before anything touches a device; ``jax.devices()`` then lists every
process's devices, the mesh of :mod:`separ_jax.parallel` spans them all, and XLA's collectives
(gloo between CPU processes) join them. The result equals the one-process run up to the order
of floating-point reductions (``tests/test_multihost.py``).

The run directory belongs to process 0 alone (hosts need not share a file system):
:func:`is_writer` plans, reads and writes the run; :func:`on_writer` / :func:`everywhere` run
a step on process 0 / on every process and make a failure stop every process;
:func:`share` / :func:`share_json` hand process 0's values to all; :func:`place` and
:func:`to_host` move state between host memory and the global mesh. On one process every
function here is a plain call or the identity.
"""

from __future__ import annotations

import json
import re

import jax
import numpy as np

from env.errors import InputError

_COORDINATOR = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):(?P<port>[0-9]{1,5})$")
MAX_PROCESSES = 65536


def check_flags(coordinator: str | None, num_processes: int | None, process_id: int | None) -> bool:
    """Checks ``--coordinator HOST:PORT --num-processes P --process-id I`` (all three or none).

    Returns whether they were given. Raises a one-line :class:`InputError` naming the flag for a
    missing companion, a malformed address or port, ``P`` outside 1..65536 or ``I`` outside
    0..P-1. Touches no device (the CLI calls it before :func:`initialize`).
    """
    given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
    if all(v is None for v in given.values()):
        return False
    missing = [flag for flag, v in given.items() if v is None]
    if missing:
        raise InputError(f"{missing[0]}: missing: multi-host training needs --coordinator HOST:PORT, "
                         f"--num-processes P and --process-id I together")
    m = _COORDINATOR.match(coordinator)
    if not m or not 1 <= int(m["port"]) <= 65535:
        raise InputError(f"--coordinator: must be HOST:PORT (port 1..65535, e.g. 10.0.0.1:1234), got {coordinator!r}")
    if isinstance(num_processes, bool) or not isinstance(num_processes, int) or not 1 <= num_processes <= MAX_PROCESSES:
        raise InputError(f"--num-processes: must be an integer in 1..{MAX_PROCESSES}, got {num_processes!r}")
    if isinstance(process_id, bool) or not isinstance(process_id, int) or not 0 <= process_id < num_processes:
        raise InputError(f"--process-id: must be an integer in 0..{num_processes - 1} (below --num-processes), "
                         f"got {process_id!r}")
    return True


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Joins the ``num_processes`` training processes (``jax.distributed.initialize``).

    Must run before anything touches a device. Process 0 serves the coordination service on
    ``coordinator``'s port; every process connects to it (waiting up to 5 minutes for the
    others). CPU devices exchange data through gloo (``jax_cpu_collectives_implementation``).
    A failure to join is a one-line :class:`InputError` naming ``--coordinator``.
    """
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)
    except Exception as e:  # the runtime's messages run over many lines
        first = next((line.strip() for line in str(e).splitlines() if line.strip()), type(e).__name__)
        raise InputError(f"--coordinator {coordinator}: process {process_id} of {num_processes} could not join "
                         f"the run ({first})") from None


def active() -> bool:
    """Whether this process is one of several (:func:`initialize` joined more than one)."""
    return jax.process_count() > 1


def is_writer() -> bool:
    """Whether this process owns the run directory: process 0 (always true on one process).

    Process 0 plans the run, reads the checkpoint on resume and writes the marker, config,
    metrics, checkpoints and evaluation; the other processes write nothing.
    """
    return jax.process_index() == 0


def _all_flags(flag: int) -> np.ndarray:
    """Every process's ``flag`` (an int), in process order (a collective)."""
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(np.int32(flag))).reshape(-1)


_OK, _INPUT, _OTHER = 0, 1, 2


def _code(error: BaseException | None) -> int:
    return _OK if error is None else _INPUT if isinstance(error, InputError) else _OTHER


def _raise_agreed(flags: np.ndarray, error: BaseException | None, what: str) -> None:
    if error is not None:
        raise error
    bad = [i for i, f in enumerate(flags) if f != _OK]
    if bad:
        i = bad[0]
        message = (f"{what} stopped on process {i} (its error is in process {i}'s output); "
                   f"process {jax.process_index()} stops too")
        raise InputError(message) if flags[i] == _INPUT else RuntimeError(message)


def on_writer(fn, what: str = "the run"):
    """``fn()`` on process 0 only; its result there, ``None`` on the others.

    Every process calls this at the same point. When ``fn`` raises on process 0, it re-raises
    there and every other process raises too (an :class:`InputError` for an InputError, else a
    RuntimeError, naming process 0), so no process is left waiting for the others. On one
    process: ``fn()``.
    """
    return _agreed(fn, is_writer(), what)


def _agreed(fn, run_here: bool, what: str):
    """``fn()`` where ``run_here`` (else None), then every process raises if any did."""
    if not active():
        return fn()
    result, error = None, None
    if run_here:
        try:
            result = fn()
        except Exception as e:
            error = e
    _raise_agreed(_all_flags(_code(error)), error, what)
    return result


def everywhere(fn, what: str = "the run"):
    """``fn()`` on every process; if it raises on any, it raises on all (the others name it).

    For steps that are the same everywhere but read a host's own files (a ``--config`` TOML, a
    map file). On one process: ``fn()``.
    """
    return _agreed(fn, True, what)


def share(tree):
    """Process 0's ``tree`` (arrays; every process passes one of the same shapes and dtypes) as
    numpy arrays on every process. On one process: ``tree`` unchanged."""
    if not active():
        return tree
    from jax.experimental import multihost_utils

    return multihost_utils.broadcast_one_to_all(jax.tree.map(np.asarray, tree))


def share_json(value):
    """Process 0's JSON-able ``value`` on every process (others pass anything, e.g. ``None``).
    On one process: ``value`` unchanged."""
    if not active():
        return value
    data = np.frombuffer(json.dumps(value, sort_keys=True).encode("utf-8"), np.uint8) if is_writer() else None
    size = int(share(np.int64(0 if data is None else data.size)))
    buffer = np.zeros(size, np.uint8)
    if data is not None:
        buffer[:] = data
    return json.loads(bytes(share(buffer)).decode("utf-8"))


def place(tree, shardings):
    """``tree`` (host data each process holds in full and alike) laid out with ``shardings`` (a
    matching pytree of global shardings): every process fills only its own devices' shards
    (``jax.make_array_from_callback``; ``jax.device_put`` of process-local arrays would check
    every leaf across processes first)."""
    def put(x, sharding):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, tree, shardings)


def to_host(tree, mesh=None):
    """``tree`` as host (numpy) data on every process; a collective when several processes hold
    it: every process must call it at the same point.

    ``mesh``: the mesh the tree is laid out on (:attr:`separ_jax.train.Trainer.mesh`). Leaves split
    across processes are gathered in one compiled all-gather to a replicated layout. On one
    process (or without a mesh) ``tree`` comes back unchanged: the checkpoint writer converts it.
    """
    if not active() or mesh is None:
        return tree
    from jax.sharding import NamedSharding, PartitionSpec

    replicated = NamedSharding(mesh, PartitionSpec())
    gathered = _gather(replicated)(tree)
    return jax.tree.map(lambda x: np.asarray(x.addressable_data(0)), gathered)


_GATHERS: dict = {}


def _gather(replicated):
    """One jitted identity with replicated outputs per mesh (an all-gather of split leaves)."""
    if replicated not in _GATHERS:
        _GATHERS[replicated] = jax.jit(lambda t: t, out_shardings=replicated)
    return _GATHERS[replicated]


def data_parallel_devices(devices: int) -> int:
    """The ``devices`` config value to train with across processes.

    ``1`` (the default: one device, no sharding) cannot take part in a run of several
    processes, so it is read as ``0``: every device of every process. ``0`` and the global
    device count are kept; anything else is a one-line :class:`InputError` (a mesh over some of
    the devices would leave processes without a share of the environments).
    """
    total = jax.device_count()
    if devices == 1 or devices == 0 or devices == total:
        return 0 if devices == 1 else devices
    raise InputError(f"config: devices={devices}: with --num-processes the environments are split over every "
                     f"device of every process: devices must be 0 (all {total}) or {total}")
