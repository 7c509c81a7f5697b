"""Helpers shared by the tests: run ``separ`` in-process and check one-line errors."""

from __future__ import annotations

from separ_jax.cli import main


def run_cli(capsys, *argv: str):
    """``(status, stdout, stderr)`` of ``separ ARGV...`` run in this process."""
    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def assert_one_line_error(status, err, *fragments):
    """Exit status 2 and exactly one ``separ: error: ...`` line containing every fragment."""
    assert status == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("separ: error: ") and "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def assert_one_line_input_error(excinfo, *fragments: str) -> str:
    """The message of a raised :class:`env.errors.InputError` (``pytest.raises`` info): one line
    containing every fragment. Returns it."""
    msg = str(excinfo.value)
    assert "\n" not in msg
    for fragment in fragments:
        assert fragment in msg, f"{fragment!r} not in {msg!r}"
    return msg
