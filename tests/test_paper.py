"""``python -m benchmarks.paper``: the paper's experiments, one command each.

Behaviour checked, in tiny settings (warehouse_tiny, 4 agents, 8 steps, a freshly initialised
smoke-sized network: what is measured is the plumbing, not the policy's quality):

* each experiment's core function returns its documented keys; SePar / PIBT ratios are the
  ratio of the reported numbers; the policies face the same instances (an ablation given the
  same network reports the same numbers as SePar greedy);
* an ablation without a checkpoint is reported as ``{"available": false, "reason"}``;
* the POGEMA experiment's own PIBT (the path SePar also runs through) gives
  ``benchmarks/pogema_suite.py``'s numbers exactly on the same setting, and the anchors' rows are
  read and labelled with their source;
* PNGs are written and non-empty with matplotlib, and without it the JSON and Markdown still are,
  with one line saying how to get the PNG;
* bad input is one ``paper: error:`` line and exit status 2, before any long work.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from benchmarks import learning, pogema_suite
from benchmarks.paper import cli, common, ood, plotting, pogema, runtime, throughput

TINY = dict(maps=["warehouse_tiny"], agents=[4], steps=8, episodes=2, seed=0)


@pytest.fixture(scope="module")
def fresh_policy():
    """A :class:`common.TrainedPolicy` of the smoke config with freshly initialised parameters."""
    import jax

    from separ_jax.config import resolve_config
    from separ_jax.model.api import SeparModel

    config = resolve_config("smoke", None, [])
    params = SeparModel(config.model.model_config(config.env.fov)).init(jax.random.PRNGKey(0), 4)
    return common.TrainedPolicy("fresh", config, params)


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory, fresh_policy):
    """That network written as a policy file (what ``separ_jax.policy_io.save_policy`` writes)."""
    from separ_jax import checkpoint, losses
    from separ_jax.config import flatten
    from separ_jax.policy_io import POLICY_KIND

    config = fresh_policy.config
    path = tmp_path_factory.mktemp("policy") / "policy.msgpack"
    tree = {"params": fresh_policy.params,
            "value_stats": losses.ValueStats.zeros() if config.ppo.value_norm else None}
    checkpoint.save(str(path), tree, {"kind": POLICY_KIND, "config": flatten(config), "iteration": 0})
    return str(path)


@pytest.fixture(scope="module")
def throughput_result(fresh_policy):
    return throughput.run({"warehouse_tiny": fresh_policy}, **TINY, ablations={"rl_only": fresh_policy})


def rows_by(result, **match):
    return {r["policy"]: r for r in result["rows"] if all(r[k] == v for k, v in match.items())}


# ----------------------------------------------------------------------------- throughput
def test_throughput_rows_ratios_and_variants(throughput_result, fresh_policy):
    r = throughput_result
    assert r["experiment"] == "throughput" and r["settings"]["task"] == "mapd"
    by = rows_by(r, map="warehouse_tiny", agents=4)
    # the smoke config trains with the shield: greedy is reported with and without it
    assert fresh_policy.config.model.shield
    assert set(by) == {"separ_greedy", "separ_sampled", "separ_greedy_no_shield", "pibt", "pibt_swap", "rl_only"}
    pibt, swap = by["pibt"]["throughput"], by["pibt_swap"]["throughput"]
    assert pibt > 0 and by["pibt"]["collisions"] == 0  # PIBT plans conflict-free joint actions
    assert swap > 0 and by["pibt_swap"]["collisions"] == 0  # so does PIBT with swap
    for name, row in by.items():
        assert row["ratio_to_pibt"] == pytest.approx(row["throughput"] / pibt, rel=1e-12)
        assert row["ratio_to_pibt_swap"] == pytest.approx(row["throughput"] / swap, rel=1e-12)
        assert row["episodes"] == 2 and row["throughput"] >= row["deliveries_per_step"] >= 0
    # the same network as an "ablation" plays the same instances: the same numbers as greedy
    assert by["rl_only"]["throughput"] == by["separ_greedy"]["throughput"]
    assert by["rl_only"]["collisions"] == by["separ_greedy"]["collisions"]


def test_throughput_reports_missing_ablations(throughput_result):
    ab = throughput_result["ablations"]
    assert ab["rl_only"]["available"] is True and ab["rl_only"]["spec"] == "fresh"
    for name in ("bc_only", "follower"):
        assert ab[name]["available"] is False and ab[name]["reason"]
    assert "observation" in ab["follower"]["reason"]
    assert throughput_result["anchors"]["available"] is False
    md = throughput.markdown(throughput_result)
    assert "| N | separ_greedy |" in md and "follower" in md


def test_ablation_specs_default_to_the_shipped_ones_and_take_per_map_overrides(monkeypatch):
    from separ_jax.pretrained import registry

    maps = ["warehouse_small", "warehouse_large"]
    monkeypatch.setattr(registry, "available", lambda: ["mazes", "warehouse_small_rl_only", "warehouse_large_bc_only"])
    specs = throughput.ablation_specs([], maps)
    assert specs == {"rl_only": {"warehouse_small": "pretrained:warehouse_small_rl_only"},
                     "bc_only": {"warehouse_large": "pretrained:warehouse_large_bc_only"}}
    specs = throughput.ablation_specs(["rl_only=warehouse_large=runs/a", "mine=runs/b=c"], maps)
    assert specs["rl_only"] == {"warehouse_small": "pretrained:warehouse_small_rl_only",
                                "warehouse_large": "runs/a"}
    # a value whose head is not a map is a spec for every map ('=' may be part of a path)
    assert specs["mine"] == {"warehouse_small": "runs/b=c", "warehouse_large": "runs/b=c"}
    monkeypatch.setattr(registry, "available", lambda: [])
    assert throughput.ablation_specs([], maps) == {}
    with pytest.raises(common.InputError, match="--policy"):
        throughput.ablation_specs(["rl_only=warehouse_small="], maps)


def test_an_ablation_given_for_another_map_only_gets_no_rows(fresh_policy):
    r = throughput.run({"warehouse_tiny": fresh_policy}, ["warehouse_tiny"], [4], 4, 1, sampled=False,
                       other_shield=False, ablations={"bc_only": {"warehouse_tiny": fresh_policy}, "rl_only": {"warehouse_small": fresh_policy}})
    assert set(rows_by(r, map="warehouse_tiny", agents=4)) == {"bc_only", "separ_greedy", "pibt", "pibt_swap"}
    assert "rl_only" not in rows_by(r, map="warehouse_tiny", agents=4)
    assert r["ablations"]["rl_only"]["available"] is False
    assert set(r["ablations"]["bc_only"]["maps"]) == {"warehouse_tiny"}
    assert "warehouse_tiny: `fresh`" in throughput.markdown(r)


def test_a_policy_without_the_shield_is_also_reported_with_it(fresh_policy):
    name, other = throughput.shield_variant(fresh_policy.with_shield(False))
    assert name == "separ_greedy_shield" and other.config.model.shield
    assert other.params is fresh_policy.params


# ----------------------------------------------------------------------------- ood
@pytest.mark.slow  # compiles rollouts of its own: kept out of the default suite's time budget
def test_ood_normalises_by_pibt_on_the_same_instances(fresh_policy, throughput_result):
    r = ood.run(fresh_policy, **TINY)
    assert {"settings", "policy", "rows", "normalised", "anchors", "paper"} <= set(r)
    by = rows_by(r, map="warehouse_tiny", agents=4)
    (norm,) = r["normalised"]
    assert norm["separ_over_pibt"] == pytest.approx(by["separ_greedy"]["throughput"] / by["pibt"]["throughput"])
    assert norm["separ_over_pibt_swap"] == pytest.approx(by["separ_greedy"]["throughput"] /
                                                         by["pibt_swap"]["throughput"])
    # the same keys, the same env: the throughput experiment's numbers
    same = rows_by(throughput_result, map="warehouse_tiny", agents=4)
    assert by["pibt"]["throughput"] == same["pibt"]["throughput"]
    assert by["pibt_swap"]["throughput"] == same["pibt_swap"]["throughput"]
    assert by["separ_greedy"]["throughput"] == same["separ_greedy"]["throughput"]


# ----------------------------------------------------------------------------- runtime
@pytest.mark.slow  # compiles rollouts of its own: kept out of the default suite's time budget
def test_runtime_rows_and_fitted_exponent(fresh_policy):
    r = runtime.run(fresh_policy, agents=[4, 6], map_name="warehouse_tiny", batch=1, repeats=1)
    assert [row["agents"] for row in r["rows"]] == [4, 6]
    for row in r["rows"]:
        assert row["separ_ms_per_env_step"] > 0 and row["pibt_ms_per_env_step"] > 0
        assert row["separ_with_observe_ms_per_env_step"] == pytest.approx(
            row["separ_ms_per_env_step"] + row["observe_ms_per_env_step"])
        assert row["order"] == fresh_policy.config.loss.order
    ms = [row["separ_ms_per_env_step"] for row in r["rows"]]
    assert r["fits"]["k_separ"] == pytest.approx(np.log(ms[1] / ms[0]) / np.log(6 / 4))
    assert set(r["fits"]) == {"k_separ", "k_pibt", "k_separ_with_observe"}
    assert "k = " in runtime.markdown(r)


# ----------------------------------------------------------------------------- pogema
@pytest.mark.slow  # compiles rollouts of its own: kept out of the default suite's time budget
def test_pogema_pibt_is_the_suites(shared_maps):
    bset = pogema.SETS["mazes-one-shot"]
    instances = bset.instances(2)
    root = shared_maps / "mazes"
    ours = pogema.evaluate_batch(pogema.load_batch(root, bset, 4, instances), None)
    theirs = pogema_suite.run_setting("mapf", 4, [m for m, _ in instances], root)
    for key in ("success", "isr", "soc", "soc_success", "makespan_success", "collisions", "maps", "steps"):
        assert ours[key] == theirs[key], key


@pytest.mark.slow  # compiles rollouts of its own: kept out of the default suite's time budget
def test_pogema_run_ratios_and_anchors(shared_maps, fresh_policy):
    r = pogema.run({"mazes": fresh_policy}, ["mazes-one-shot"], {"mazes-one-shot": [4]}, maps=2, root=shared_maps)
    by = rows_by(r, set="mazes-one-shot", agents=4)
    assert set(by) == {"pibt", "separ_greedy"}
    for row in by.values():
        assert row["ratio_to_pibt"] == common.ratio(row["success"], by["pibt"]["success"])
        assert row["soc_ratio_to_pibt"] == pytest.approx(row["soc"] / by["pibt"]["soc"])
        assert row["maps"] == 2 and row["steps"] == 128
    anchors = r["anchors"]["mazes-one-shot"]
    if not anchors["available"]:
        pytest.skip(f"anchors not found: {anchors.get('reason')}")
    lacam = next(a for a in anchors["series"] if a["method"] == "LaCAM")
    assert lacam["label"] == f"LaCAM ({lacam['source']})" and lacam["source"]
    assert lacam["agents"] == sorted(lacam["agents"]) and 64 in lacam["agents"]
    md = pogema.markdown(r)
    assert "LaCAM*" in md and lacam["source"] in md


# ----------------------------------------------------------------------------- anchors
def test_anchors_are_read_filtered_and_labelled(tmp_path):
    csv = tmp_path / "a.csv"
    csv.write_text("map_set,task,metric,episode_steps,agents,method,value,source\n"
                   "mazes,lifelong,avg_throughput,128,16,X,0.9,paper A\n"
                   "mazes,lifelong,avg_throughput,128,8,X,0.5,paper A\n"
                   "mazes,one-shot,success_rate,128,8,Y,1,paper B\n")
    rows = common.read_anchors(csv, "mazes", "lifelong", "avg_throughput")
    assert [(r["agents"], r["value"]) for r in rows] == [(16, 0.9), (8, 0.5)]
    (series,) = common.anchor_series(rows)
    assert series == {"method": "X", "source": "paper A", "label": "X (paper A)", "agents": [8, 16],
                      "values": [0.5, 0.9]}
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(common.InputError, match="not the anchors csv"):
        common.read_anchors(bad)
    with pytest.raises(common.InputError, match="cannot read"):
        common.read_anchors(tmp_path / "missing.csv")


def test_the_shared_anchors_hold_the_pogema_sets(shared_maps):
    if not common.ANCHORS.is_file():
        pytest.skip(f"anchors not found at {common.ANCHORS}")
    out = pogema.anchors_of(list(pogema.SETS))
    for name, a in out.items():
        assert a["available"], name
        assert a["episode_steps"] == [256 if name == "warehouse-lifelong" else 128]
        assert all(s["source"] and s["label"].endswith(f"({s['source']})") for s in a["series"])


# ----------------------------------------------------------------------------- plots and files
def synthetic(name: str) -> dict:
    """A small result of experiment ``name`` in its documented layout, for the plots."""
    if name == "throughput":
        rows = [{"map": m, "agents": n, "policy": p, "throughput": t, "ratio_to_pibt": t / 0.4, "ratio_to_pibt_swap": t / 0.5}
                for m in ("a", "b") for n in (32, 64)
                for p, t in (("separ_greedy", 0.3), ("pibt", 0.4), ("pibt_swap", 0.5))]
        return {"settings": {"maps": ["a", "b"], "agents": [32, 64], "steps": 10}, "rows": rows}
    if name == "ood":
        return {"settings": {"maps": ["h1", "h2"], "agents": [32, 64], "steps": 10}, "policy": {"trained_map": "x"},
                "normalised": [{"map": m, "agents": n, "separ_over_pibt": 0.5, "separ_over_pibt_swap": 0.4}
                               for m in ("h1", "h2") for n in (32, 64)]}
    if name == "runtime":
        rows = [{"agents": n, "separ_ms_per_env_step": n / 10, "pibt_ms_per_env_step": n / 100,
                 "separ_with_observe_ms_per_env_step": n / 8} for n in (32, 64)]
        return {"settings": {"map": "m"}, "policy": {"preset": "tiny"}, "rows": rows,
                "fits": {"k_separ": 1.0, "k_pibt": 1.0, "k_separ_with_observe": None}}
    rows = [{"set": "mazes-one-shot", "agents": 8, "policy": "pibt", "success": 0.5, "soc": 100.0},
            {"set": "mazes-lifelong", "agents": 8, "policy": "pibt", "throughput": 0.4}]
    series = [{"method": "M", "source": "S", "label": "M (S)", "agents": [8, 16], "values": [0.6, 0.7]}]
    return {"settings": {"sets": ["mazes-one-shot", "mazes-lifelong"], "agents": {"mazes-one-shot": [8],
                         "mazes-lifelong": [8]}, "maps": 2},
            "rows": rows, "anchors": {"mazes-one-shot": {"series": series}, "mazes-lifelong": {"series": series}}}


@pytest.mark.parametrize("module", [throughput, ood, runtime, pogema], ids=lambda m: m.NAME)
def test_each_plot_writes_a_png(tmp_path, module):
    pytest.importorskip("matplotlib")
    path = tmp_path / f"{module.NAME}.png"
    assert module.plot(synthetic(module.NAME), str(path)) is None
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_without_matplotlib_json_and_markdown_are_still_written(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    assert "separ-jax[plot]" in plotting.missing()

    class Fake:
        plot = staticmethod(ood.plot)
        markdown = staticmethod(lambda result: "# table")

    lines = []
    monkeypatch.setattr(common, "machine", lambda: {"cpu_count": 1})
    files = cli.write_outputs("ood", Fake, synthetic("ood"), tmp_path, ["ood"], True, lines.append)
    assert files["png"] is None and not (tmp_path / "ood.png").exists()
    assert json.loads((tmp_path / "ood.json").read_text())["files"]["png_missing"] == files["png_missing"]
    assert (tmp_path / "ood.md").read_text().startswith("# table")
    assert len(lines) == 1 and "separ-jax[plot]" in lines[0]


def test_learning_curve_plot_uses_matplotlib(tmp_path):
    pytest.importorskip("matplotlib")
    curve = [{"train_seconds": t, "fraction_of_expert": f} for t, f in ((0, 0.0), (30, 0.5), (60, 0.9))]
    inst = {"map": "warehouse_small", "num_agents": 8, "episodes": 4, "max_steps": 128}
    path = tmp_path / "curve.png"
    learning.plot([{"variant": "mixed", "curve": curve, "instances": inst},
                   {"variant": "rl_only", "curve": curve[:2], "instances": inst}], str(path))
    assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 5000


# ----------------------------------------------------------------------------- the command line
@pytest.mark.parametrize("argv,needle", [
    ([], "NAME"),
    (["nope"], "invalid choice: 'nope'"),
    (["throughput", "--agents", "0"], "--agents: must be an integer in 1..32768, got 0"),
    (["ood", "--steps", "0"], "--steps: must be an integer in 1..10000000"),
    (["runtime", "--repeats", "0"], "--repeats"),
    (["throughput", "--checkpoint", "/nonexistent/run"], "--checkpoint /nonexistent/run"),
    (["ood", "--checkpoint", "pretrained:nope"], "no such pretrained policy"),
    (["throughput", "--policy", "rl_only"], "--policy 'rl_only': expected NAME=SPEC"),
    (["runtime", "--out", __file__], "exists and is not a directory"),
    (["pogema", "--root", "/nonexistent/maps"], "--root /nonexistent/maps"),
    (["pogema", "--sets", "random"], "invalid choice: 'random'"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, argv, needle):
    status = cli.main(argv)
    out, err = capsys.readouterr()
    assert status == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("paper: error: ") and needle in lines[0], err


def test_cli_writes_json_markdown_png(capsys, tmp_path, policy_file):
    out = tmp_path / "out"
    status = cli.main(["ood", "--checkpoint", policy_file, "--maps", "warehouse_tiny", "--agents", "4", "--steps", "8",
                       "--episodes", "2", "--out", str(out), "--json"])
    stdout, err = capsys.readouterr()
    assert status == 0, err
    result = json.loads(stdout)
    assert result == json.loads((out / "ood.json").read_text())
    assert result["policy"]["spec"] == policy_file and result["settings"]["agents"] == [4]
    assert result["machine"]["cpu_count"] >= 1 and result["wall_s"] > 0 and result["quick"] is False
    assert "| warehouse_tiny |" in (out / "ood.md").read_text()
    if plotting.missing() is None:
        assert (out / "ood.png").stat().st_size > 0 and result["files"]["png"] == "ood.png"


def test_lmapf_rows_halves_and_published_rows(shared_maps, capsys, tmp_path, policy_file):
    from benchmarks.paper import lmapf

    status = cli.main(["lmapf", "--maps", "warehouse_small", "--agents", "8", "--steps", "6", "--episodes", "1",
                       "--checkpoint", f"mine={policy_file}", "--out", str(tmp_path), "--json"])
    result = json.loads(capsys.readouterr().out)
    assert status == 0 and result["settings"]["sweep"] == []  # --maps given: no sweep
    names = [r["policy"] for r in result["rows"]]
    assert names == ["pibt", "pibt_swap", "pibt_guidance_graph", "pibt_guidance_graph_searched", "mine"]
    for r in result["rows"]:
        assert r["throughput_first_half"] * 3 + r["throughput_second_half"] * 3 == pytest.approx(r["throughput"] * 6)
    published = {(p["map"], p["method"]): p["value"] for p in result["published"]}
    assert published[("warehouse_small", "PIBT+static guidance")] == 9.91 and len(result["published"]) == 17
    assert (tmp_path / "lmapf.md").read_text().count("| warehouse_small | 8 |") == 1
    assert cli.main(["lmapf", "--maps", "warehouse_tiny"]) == 2
    assert "not one of the small lmapf maps" in capsys.readouterr().err
    assert lmapf.plot(result, str(tmp_path / "p.png")) in (None, plotting.missing())
