"""The machine a benchmark ran on, for its report (every benchmark prints and records it)."""

from __future__ import annotations

import os
import platform


def machine() -> dict:
    """Platform, processor, CPU count, JAX backend and device, versions and the load average
    at the time of the call (the load says whether other jobs shared the machine)."""
    import jax

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(),
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }


def describe(m: dict) -> str:
    """One line of :func:`machine`'s facts."""
    return (f"{m['processor']}, {m['cpu_count']} CPUs, {m['platform']}, jax {m['jax']} {m['backend']} "
            f"({m['device']}), python {m['python']}, load average {m['load_average']}")
