"""Files and safety: bad files, non-finite config values, foreign or unwritable ``--out``
directories, run-directory markers, resume and ``--force``.

Every refusal is checked the same way: exit status 2, exactly one ``separ: error: ...`` line,
and the tree under ``tmp_path`` byte-for-byte unchanged (md5 of every file, no new file or
directory). Refusals come before any training; the tests that need a real run share one smoke
trainer (one compile) and one finished 2-iteration run, copied where a test changes it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil

import numpy as np
import pytest

from env.errors import InputError
from separ_jax import checkpoint, driver
from separ_jax.config import resolve_config, to_toml
from separ_jax.driver import MARKER, run_training
from separ_jax.policy_io import load_policy
from separ_jax.progress import read_metrics
from cli_helpers import assert_one_line_error, run_cli

BASE = ["iterations=2", "chunk=1", "eval_episodes=0"]
SMOKE_CLI = ["train", "--preset", "smoke", *[a for kv in BASE for a in ("--set", kv)]]


def base_config(*extra):
    return resolve_config("smoke", None, [*BASE, *extra])


def quiet(_msg):
    pass


def train(config, out, trainer, **kw):
    return run_training(config, str(out), log=quiet, progress_stream=open(os.devnull, "w"), trainer=trainer, **kw)


def snapshot(root) -> dict:
    """Every file and directory under ``root``: relative path -> md5 (None for a directory)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = None
        for f in filenames:
            path = os.path.join(dirpath, f)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, root)] = hashlib.md5(fh.read()).hexdigest()
    return out


def assert_refused(capsys, root, argv, *fragments):
    """``separ ARGV`` is one error line with ``fragments`` and leaves ``root`` unchanged."""
    before = snapshot(root)
    status, out, err = run_cli(capsys, *argv)
    assert_one_line_error(status, err, *fragments)
    assert out == ""
    assert snapshot(root) == before


def strip(rows):
    return [{k: v for k, v in r.items() if k != "agent_steps_per_s"} for r in rows]


def write_marked_dir(path, config, metrics_rows=0):
    """A run directory as a run killed before its first checkpoint leaves it: marker, config,
    ``metrics_rows`` metrics lines (iterations 1..N), no checkpoint."""
    os.makedirs(path)
    with open(os.path.join(path, MARKER), "w") as f:
        json.dump({"format": driver.MARKER_FORMAT, "created": "2000-01-01T00:00:00"}, f)
    with open(os.path.join(path, "config.toml"), "w") as f:
        f.write(to_toml(config))
    with open(os.path.join(path, "metrics.jsonl"), "w") as f:
        for i in range(1, metrics_rows + 1):
            f.write(json.dumps({"iteration": i, "loss": 9.0}) + "\n")


@pytest.fixture(scope="module")
def trainer(smoke_trainer):
    return smoke_trainer  # the session's smoke trainer: base_config() compiles the same chunk


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, trainer):
    """A finished 2-iteration smoke run (do not change it: copy it with :func:`copy_run`)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    train(base_config(), out, trainer)
    return out


def copy_run(finished_run, tmp_path, name="run"):
    dst = tmp_path / name
    shutil.copytree(finished_run, dst)
    return dst


# --- 1. unreadable inputs and unusable --out: one line, nothing written -------------------------


def test_non_utf8_toml_config(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe")
    assert_refused(capsys, tmp_path, ["train", "--config", str(bad), "--print-config"], "bad.toml", "UTF-8")
    assert_refused(capsys, tmp_path, ["train", "--config", str(bad), "--out", str(tmp_path / "out")], "bad.toml")


def test_non_utf8_config_of_a_run_directory(capsys, tmp_path):
    run = tmp_path / "run"
    write_marked_dir(run, base_config())
    (run / "config.toml").write_bytes(b"iterations = 2\n\xff\n")
    assert_refused(capsys, tmp_path, ["train", "--resume", "--out", str(run)], "config.toml", "UTF-8")


@pytest.mark.parametrize("meta,fragment", [
    ({"iteration": 1}, "has no config"),
    ({"config": 5, "iteration": 1}, "not an object (int)"),
    ({"config": ["a"], "iteration": 1}, "not an object (list)"),
    ([1, 2], "not a separ-jax checkpoint"),
    ("text", "not a separ-jax checkpoint"),
    ({"config": {"ppo.lr": "inf"}, "iteration": 1}, "ppo.lr must be a finite float"),
])
def test_checkpoint_metadata_that_is_not_ours(capsys, tmp_path, meta, fragment):
    ckpt = tmp_path / "c.msgpack"
    checkpoint.save(str(ckpt), {"a": np.zeros(2, np.float32)}, meta)
    with pytest.raises(InputError, match="c.msgpack") as e:
        load_policy(str(ckpt))
    assert fragment in str(e.value)
    assert_refused(capsys, tmp_path, ["eval", "--checkpoint", str(ckpt), "--map", "warehouse_tiny", "--agents", "3",
                                      "--steps", "10"], "c.msgpack", fragment)
    # The same checkpoint in a run directory: --resume refuses it, and leaves the directory alone.
    run = tmp_path / "run"
    write_marked_dir(run, base_config(), metrics_rows=2)
    shutil.copy(ckpt, run / checkpoint.FILENAME)
    assert_refused(capsys, tmp_path, ["train", "--resume", "--out", str(run)], checkpoint.FILENAME, fragment)


def test_out_that_is_a_file_or_under_a_file(capsys, tmp_path):
    (tmp_path / "afile").write_text("user data\n")
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--out", str(tmp_path / "afile")], "afile", "not a directory")
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--out", str(tmp_path / "afile" / "sub" / "run")], "afile",
                   "not a directory")
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--force", "--out", str(tmp_path / "afile")], "afile")
    assert_refused(capsys, tmp_path, ["train", "--resume", "--out", str(tmp_path / "afile")], "afile")


def test_out_that_is_not_writable_as_any_user(capsys, tmp_path, monkeypatch):
    # os.access is what the check asks; patched, the test holds when run as root too (CI runs as
    # root, which may write into a read-only folder, so a chmod-based test could not fail there).
    locked = {str(tmp_path / "ro")}
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: str(p) not in locked and real_access(p, mode, **kw))
    (tmp_path / "ro").mkdir()
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--out", str(tmp_path / "ro")], "ro", "not writable")
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--out", str(tmp_path / "ro" / "a" / "b")], "ro", "not writable")


def test_a_failing_first_write_leaves_nothing(tmp_path, trainer, monkeypatch):
    # A write refused after the checks (a race, a full disk): one InputError, the directories
    # the run created removed again.
    def refuse(path, data):
        raise PermissionError(13, "Permission denied", path)

    monkeypatch.setattr(checkpoint, "atomic_write_bytes", refuse)
    before = snapshot(tmp_path)
    with pytest.raises(InputError, match="cannot write the run directory"):
        train(base_config(), tmp_path / "new" / "run", trainer)
    assert snapshot(tmp_path) == before


# --- 2. a user's directory is never written -------------------------------------------------------


@pytest.fixture
def user_dir(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    (d / "config.toml").write_text("# my own notes, not a separ config\n")
    (d / "metrics.jsonl").write_text('{"iteration": 1, "mine": true}\n{"iteration": 7, "mine": true}\n')
    (d / "eval.json").write_text('{"mine": true}\n')
    return d


def test_a_users_directory_is_refused(capsys, tmp_path, user_dir):
    for extra in ([], ["--force"]):
        assert_refused(capsys, tmp_path, [*SMOKE_CLI, *extra, "--out", str(user_dir)], str(user_dir),
                       "not a separ run directory")
    assert_refused(capsys, tmp_path, ["train", "--resume", "--out", str(user_dir)], str(user_dir), "not a run directory")


@pytest.mark.parametrize("marker", [b"{}", b'{"format": "something-else"}', b"\xff", b"[1]", b""])
def test_a_marker_that_is_not_ours_is_no_marker(capsys, tmp_path, user_dir, marker):
    (user_dir / MARKER).write_bytes(marker)
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--force", "--out", str(user_dir)], "not a separ run directory")
    assert_refused(capsys, tmp_path, ["train", "--resume", "--out", str(user_dir)], "not a run directory")


def test_a_users_file_named_like_a_checkpoint_is_not_ours(capsys, tmp_path, user_dir):
    (user_dir / checkpoint.FILENAME).write_bytes(b"\x00not ours")
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--force", "--out", str(user_dir)], "not a separ run directory")
    assert_refused(capsys, tmp_path, ["train", "--resume", "--out", str(user_dir)], "not a run directory")


# --- 3. a run directory: refused fresh, resumed cleanly -----------------------------------------


def test_a_fresh_run_into_a_run_directory_is_refused(capsys, tmp_path, finished_run):
    killed = tmp_path / "killed"  # killed before its first checkpoint: marker, config, 5 metrics rows
    write_marked_dir(killed, base_config(), metrics_rows=5)
    done = copy_run(finished_run, tmp_path)
    for run in (killed, done):
        assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--out", str(run)], "holds a run already", "--resume", "--force")


def test_resume_and_force_exclude_each_other(capsys, tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path)
    assert_refused(capsys, tmp_path, ["train", "--resume", "--force", "--out", str(run)], "--resume and --force")
    with pytest.raises(InputError, match="exclude each other"):
        driver.plan_run(base_config(), str(run), resume=True, force=True)


def test_resume_before_the_first_checkpoint_starts_clean(tmp_path, trainer, finished_run):
    run = tmp_path / "killed"
    write_marked_dir(run, base_config(), metrics_rows=5)
    result = train(base_config(), run, trainer, resume=True)
    assert result.iterations == 2
    rows = read_metrics(str(run / "metrics.jsonl"))
    assert [r["iteration"] for r in rows] == [1, 2]  # the 5 stale rows are gone, not appended to
    # Starting clean is starting fresh: the same rows as the uninterrupted run.
    assert strip(rows) == strip(read_metrics(str(finished_run / "metrics.jsonl")))


def test_a_fresh_run_writes_the_marker_first(finished_run):
    marker = json.loads((finished_run / MARKER).read_text())
    assert marker["format"] == driver.MARKER_FORMAT and "created" in marker
    assert sorted(os.listdir(finished_run)) == sorted([MARKER, "config.toml", "metrics.jsonl", checkpoint.FILENAME])
    assert driver.inspect_run_dir(str(finished_run)).state == "run"


# --- 4. resume cannot shorten a run ----------------------------------------------------------------


def test_resume_below_the_checkpoint_is_refused(capsys, tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path)
    assert_refused(capsys, tmp_path, ["train", "--resume", "--out", str(run), "--set", "iterations=1"],
                   "iteration 2", "iterations=1", "below")


def test_resume_of_a_finished_run_reports_its_last_row(tmp_path, trainer, finished_run):
    run = copy_run(finished_run, tmp_path)
    result = train(base_config(), run, trainer, resume=True)
    assert result.iterations == 2 and result.last_metrics["iteration"] == 2
    assert result.last_metrics["throughput"] is not None
    assert strip(read_metrics(str(run / "metrics.jsonl"))) == strip(read_metrics(str(finished_run / "metrics.jsonl")))


# --- --force and run directories from before the marker -----------------------------------------


def test_force_starts_a_run_over_and_removes_only_its_own_files(tmp_path, trainer, finished_run):
    run = copy_run(finished_run, tmp_path)
    (run / "eval.json").write_text('{"old": true}\n')
    (run / "notes.txt").write_text("the user's own file\n")
    (run / "sub").mkdir()
    (run / "sub" / "x").write_text("x\n")
    result = train(base_config(), run, trainer, force=True, stop_after=1)
    assert result.iterations == 1
    assert [r["iteration"] for r in read_metrics(str(run / "metrics.jsonl"))] == [1]
    assert checkpoint.read_meta(str(run))["iteration"] == 1
    assert not (run / "eval.json").exists()
    assert (run / "notes.txt").read_text() == "the user's own file\n" and (run / "sub" / "x").read_text() == "x\n"
    assert json.loads((run / MARKER).read_text())["format"] == driver.MARKER_FORMAT


def test_force_on_a_missing_directory_is_a_fresh_run(tmp_path):
    plan = driver.plan_run(base_config(), str(tmp_path / "new"), force=True)
    assert plan.run_dir.state == "new" and plan.done == 0
    assert not (tmp_path / "new").exists()  # planning writes nothing


def test_a_run_directory_from_before_the_marker_still_resumes(capsys, tmp_path, trainer, finished_run):
    run = copy_run(finished_run, tmp_path)
    (run / MARKER).unlink()
    assert driver.inspect_run_dir(str(run)).state == "legacy"  # recognised by its checkpoint
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--out", str(run)], "holds a run already")
    result = train(base_config(), run, trainer, resume=True)
    assert result.iterations == 2
    assert json.loads((run / MARKER).read_text())["format"] == driver.MARKER_FORMAT  # adopted


# --- 5. non-finite config values ----------------------------------------------------------------


@pytest.mark.parametrize("setting,key", [("ppo.lr=inf", "ppo.lr"), ("ppo.max_grad_norm=nan", "ppo.max_grad_norm"),
                                         ("ppo.gamma=-inf", "ppo.gamma"), ("env.step_penalty=nan", "env.step_penalty"),
                                         ("ppo.lr=1e400", "ppo.lr")])
def test_non_finite_set_values_are_refused(capsys, tmp_path, setting, key):
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--set", setting, "--out", str(tmp_path / "out")], key, "finite")
    assert_refused(capsys, tmp_path, [*SMOKE_CLI, "--set", setting, "--print-config"], key, "finite")


@pytest.mark.parametrize("text,key", [("[ppo]\nlr = 1e400\n", "ppo.lr"), ("[ppo]\nclip = nan\n", "ppo.clip"),
                                      ("[env]\ncollision_penalty = -inf\n", "env.collision_penalty")])
def test_non_finite_toml_values_are_refused(capsys, tmp_path, text, key):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    assert_refused(capsys, tmp_path, ["train", "--config", str(cfg), "--out", str(tmp_path / "out")], key, "finite")


def test_non_finite_values_on_resume_are_refused(capsys, tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path)
    assert_refused(capsys, tmp_path, ["train", "--resume", "--out", str(run), "--set", "ppo.lr=inf"], "ppo.lr", "finite")
