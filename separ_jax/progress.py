"""Host-side reporting for long jobs: a one-line progress display and a JSONL metrics file.

Both live outside jit. The progress line shows done/total, rate and ETA, redrawn in place on a
terminal and printed as plain lines otherwise (CI logs). The metrics file gets one JSON object
per iteration, flushed as it is written; on resume, lines past the checkpoint are dropped (the
file is rewritten atomically) so the file reads as one uninterrupted run.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

from separ_jax.checkpoint import atomic_write_text


def _fmt_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """``update(done, extra)`` prints ``[done/total] rate unit/s ETA m:ss | extra``."""

    def __init__(self, total: int, unit: str = "it", stream=None, start: int = 0):
        self.total = total
        self.unit = unit
        self.stream = stream or sys.stderr
        self.start_done = start
        self.t0 = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, done: int, extra: str = "") -> None:
        """Draws the line for ``done`` of ``total`` units (rate and ETA since construction)."""
        elapsed = time.perf_counter() - self.t0
        rate = (done - self.start_done) / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        width = 20
        filled = int(width * done / max(self.total, 1))
        bar = "#" * filled + "." * (width - filled)
        line = f"[{bar}] {done}/{self.total} {self.unit} | {rate:.2f} {self.unit}/s | ETA {_fmt_duration(eta)}"
        if extra:
            line += f" | {extra}"
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K")
            if done >= self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


class MetricsWriter:
    """Appends JSON lines to ``path``; ``truncate_after(k)`` keeps iterations <= k only
    (``truncate_after(0)`` empties the file: a run resumed before its first checkpoint starts clean)."""

    def __init__(self, path: str):
        self.path = path
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)

    def truncate_after(self, iteration: int) -> None:
        """Keeps the leading rows with ``iteration <= iteration`` (stops at a torn or foreign
        line), rewriting the file atomically."""
        if not os.path.exists(self.path):
            return
        kept = []
        # errors="replace": a byte torn by a kill must end the kept part, not raise.
        with open(self.path, encoding="utf-8", errors="replace") as f:
            for line in f:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    break  # a line torn by a kill: everything after it is gone too
                if not isinstance(row, dict) or not isinstance(row.get("iteration"), int):
                    break  # not a row of ours: nothing from here on can be trusted either
                if row["iteration"] <= iteration:
                    kept.append(line if line.endswith("\n") else line + "\n")
        atomic_write_text(self.path, "".join(kept))

    def write(self, rows: list[dict]) -> None:
        """Appends ``rows`` as JSON lines (sorted keys), flushed and fsynced."""
        with open(self.path, "a", encoding="utf-8") as f:
            for row in rows:
                f.write(json.dumps(row, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())


def read_metrics(path: str) -> list[dict]:
    """All rows of a JSONL metrics file."""
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]
