"""Shared test fixtures.

``shared_maps`` locates the benchmark maps in ``<repo>/../shared/maps``. A user's clone has no
``../shared``: tests that need it skip with the reason. In CI (``CI`` set) a missing directory
is an error, so those tests never skip silently there.
"""

from __future__ import annotations

import os
import pathlib

import jax
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_MAPS = REPO.parent / "shared" / "maps"

# The suite's programs are tiny and run for milliseconds, but compiling them is most of the
# suite's time: XLA's LLVM optimisation level 0 compiles a training program ~1.6x faster
# (smoke chunk: 39 s vs 63 s on the 2-core CI machine) and costs nothing the tests measure.
# Numerics stay IEEE float32 (no fast-math either way); every equality the tests assert is
# between programs compiled alike. Appended, so a caller's own flags are kept; subprocesses
# inherit it.
FAST_COMPILE_FLAG = "--xla_backend_optimization_level=0"
if FAST_COMPILE_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE_FLAG}".strip()

# Many tests build a Trainer (or a model program) whose XLA program another test already
# compiled: every Trainer instance jits its own bound methods, so the in-memory jit cache does
# not see the repeat, but the persistent compilation cache (keyed by the program's HLO, the
# jax version and the backend) does. Compiling a training program costs about a minute on the
# 2-core CI machine; loading it from the cache well under a second. The cache lives in the
# (git-ignored) pytest cache directory, so a second local run starts warm; a fresh clone cold.
# Subprocesses the tests start (the CLI, multi-host runs) inherit it through the environment.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(REPO / ".pytest_cache" / "jax-compilation"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def shared_maps_dir() -> pathlib.Path:
    """The shared maps directory, or skip (fail under CI) when it is absent."""
    if SHARED_MAPS.is_dir():
        return SHARED_MAPS
    if os.environ.get("CI"):
        pytest.fail(f"CI is set but the shared maps are missing at {SHARED_MAPS}")
    pytest.skip(f"benchmark maps not found at {SHARED_MAPS} (they live beside the repository in ../shared)")


@pytest.fixture(scope="session")
def shared_maps() -> pathlib.Path:
    return shared_maps_dir()


@pytest.fixture(scope="session")
def smoke_trainer():
    """One :class:`separ_jax.train.Trainer` of the ``smoke`` preset (chunk 1) for the session.

    Runs whose config differs from it only in what the driver alone reads (iterations, seed,
    checkpoint and evaluation cadence) share its compiled chunk through
    ``run_training(..., trainer=smoke_trainer)``: the compile (~25 s here) happens once.
    """
    from separ_jax.config import resolve_config
    from separ_jax.train import Trainer

    return Trainer(resolve_config("smoke", None, ["chunk=1"]))
