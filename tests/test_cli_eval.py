"""``separ eval``: JSON and text reports for the expert and random baselines, and one-line
errors with exit status 2 for bad input."""

from __future__ import annotations

import json

import pytest

from separ_jax.cli import main

KEYS = {"throughput", "deliveries_per_step", "collisions", "ms_per_step"}


def run_cli(capsys, *argv: str):
    status = main(["eval", *argv])
    out, err = capsys.readouterr()
    return status, out, err


def test_expert_mapd_json(capsys):
    status, out, err = run_cli(capsys, "--policy", "expert", "--map", "warehouse_tiny", "--agents", "6",
                               "--steps", "40", "--json")
    assert status == 0 and err == ""
    report = json.loads(out)
    assert KEYS <= set(report)
    assert report["collisions"] == 0  # PIBT plans conflict-free joint actions
    assert report["throughput"] > 0 and report["deliveries_per_step"] > 0
    assert report["throughput"] >= report["deliveries_per_step"]  # pickups count too
    assert report["ms_per_step"] > 0
    assert (report["policy"], report["map"], report["agents"], report["steps"], report["task"]) == (
        "expert", "warehouse_tiny", 6, 40, "mapd")


def test_random_policy_collides_lmapf_json(capsys):
    status, out, err = run_cli(capsys, "--policy", "random", "--map", "warehouse_tiny", "--agents", "12",
                               "--steps", "24", "--task", "lmapf", "--seed", "3", "--json")
    assert status == 0
    report = json.loads(out)
    assert KEYS <= set(report) and report["collisions"] > 0
    assert report["blocked_per_agent_step"] == pytest.approx(report["collisions"] / (12 * 24))


def test_expert_mapf_text_reports_success_soc_makespan(capsys, tmp_path):
    grid = tmp_path / "room.txt"
    grid.write_text(".....\n.#.#.\n.....\n")
    status, out, err = run_cli(capsys, "--map", str(grid), "--agents", "3", "--steps", "30", "--task", "mapf")
    assert status == 0 and err == ""
    fields = dict(line.split(None, 1) for line in out.strip().splitlines())
    assert fields["policy"] == "expert"  # the default
    assert float(fields["success"]) == 1.0  # three agents in an open room all arrive
    assert float(fields["makespan"]) <= 12 and float(fields["soc"]) <= 3 * 12
    assert fields["collisions"].startswith("0 ")
    for key in ("throughput", "deliveries", "ms/step"):
        assert key in fields


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--map", "no_such_map", "--agents", "4", "--steps", "8"], "no_such_map"),
        (["--map", "warehouse_tiny", "--agents", "500", "--steps", "8"], "500 agents"),
        (["--map", "warehouse_tiny", "--agents", "0", "--steps", "8"], "--agents: must be an integer in 1..32768, got 0"),
        (["--map", "warehouse_tiny", "--agents", "4", "--steps", "0"], "--steps: must be an integer in 1..10000000, got 0"),
        (["--map", "warehouse_tiny", "--agents", "4", "--steps", "8", "--episodes", "0"], "--episodes"),
        # Counts far out of range: one line before any allocation (was an OverflowError
        # traceback, or gigabytes of done flags with no output).
        (["--map", "warehouse_small", "--agents", "4", "--steps", "99999999999"], "--steps: must be an integer in 1..10000000"),
        (["--map", "warehouse_small", "--agents", "99999999999", "--steps", "8"], "--agents: must be an integer in 1..32768"),
        (["--map", "warehouse_tiny", "--agents", "4", "--steps", "8", "--episodes", "5000"], "--episodes: must be an integer in 1..4096"),
        (["--map", "warehouse_tiny", "--agents", "4", "--steps", "8", "--seed", "-1"], "--seed: must be an integer in 0..4294967295"),
        (["--map", "warehouse_tiny", "--agents", "4", "--steps", "8", "--seed", str(2**32)], "--seed"),
        (["--map", "warehouse_tiny", "--agents", "4096", "--steps", "8", "--episodes", "4096"], "agent slots"),
        (["--checkpoint", "nowhere", "--map", "warehouse_tiny", "--agents", "4", "--steps", str(10**8)], "--steps"),
        (["--policy", "greedy", "--map", "warehouse_tiny", "--agents", "4", "--steps", "8"], "--policy"),
        (["--agents", "4", "--steps", "8"], "--map"),
        (["--policy", "lacam", "--map", "warehouse_tiny", "--agents", "4", "--steps", "8"], "planner lacam does not support task mapd (it supports: mapf, lmapf)"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, argv, needle):
    try:
        status = main(["eval", *argv])
    except SystemExit as e:  # argparse's own errors exit from parse_args
        status = e.code
    out, err = capsys.readouterr()
    assert status == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("separ: error:") and needle in lines[0], err


def test_mapd_on_a_map_without_stations_is_an_input_error(capsys, tmp_path):
    grid = tmp_path / "open.txt"
    grid.write_text("....\n....\n")
    status, out, err = run_cli(capsys, "--map", str(grid), "--agents", "2", "--steps", "4")
    assert status == 2 and len(err.strip().splitlines()) == 1 and "mapd" in err


def test_every_count_documents_its_range_in_help(capsys):
    assert main(["eval", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for fragment in ("(1..32768)", "(1..10000000)", "(0..4294967295; default: 0)", "(1..4096; default: 1)"):
        assert fragment in text, fragment


def test_a_long_expert_evaluation_streams_in_chunks(capsys):
    # 2,500 steps = two 1,024-step chunks and a remainder: the same report shape as one scan.
    status, out, err = run_cli(capsys, "--policy", "expert", "--map", "warehouse_tiny", "--agents", "4",
                               "--steps", "2500", "--task", "lmapf", "--json")
    assert status == 0, err
    report = json.loads(out)
    assert report["steps"] == 2500 and report["throughput"] > 0 and report["collisions"] == 0


@pytest.mark.slow
def test_lacam_mapf_json_solves_where_pibt_livelocks(capsys, tmp_path):
    # A corridor with a dead end: the agent parked on its goal in the pocket must let the other
    # pass. LaCAM plans it; the report is the env's own metrics of the executed plan.
    grid = tmp_path / "pocket.txt"
    grid.write_text(".....\n##.##\n")
    status, out, err = run_cli(capsys, "--policy", "lacam", "--map", str(grid), "--agents", "2", "--steps", "24",
                               "--task", "mapf", "--seed", "1", "--json")
    assert status == 0, err
    report = json.loads(out)
    assert report["policy"] == "lacam" and report["task"] == "mapf"
    assert report["success"] == 1.0 and report["collisions"] == 0
    assert 0 < report["makespan"] <= 24 and report["soc"] >= report["makespan"]
