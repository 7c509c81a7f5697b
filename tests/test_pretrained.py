"""Policy files, ``init_from`` (curriculum stages) and the policies shipped in the package.

Behaviour checked: a policy file holds the same network as the run it came from and is much
smaller; ``init_from`` starts a run from another run's network (and refuses another model);
``pretrained:NAME`` resolves through every loader, an unknown name is one line; each shipped
policy's model card holds its training facts, and its first (small) result is reproduced.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from env.errors import InputError
from separ_jax import checkpoint, pretrained
from separ_jax.cli import main
from separ_jax.config import resolve_config
from separ_jax.driver import _init_from, run_training
from separ_jax.policy_io import load_policy, save_policy

from cli_helpers import assert_one_line_error


def smoke(*extra):
    return resolve_config("smoke", None, ["chunk=1", "eval_episodes=0", *extra])


def train(config, out, trainer, **kw):
    return run_training(config, str(out), log=lambda _m: None, progress_stream=open(os.devnull, "w"),
                        trainer=trainer, **kw)


def same_tree(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, smoke_trainer):
    out = tmp_path_factory.mktemp("run") / "a"
    train(smoke(), out, smoke_trainer, stop_after=1)
    return str(out)


def test_policy_file_holds_the_runs_network_and_is_smaller(tmp_path, trained):
    file = str(tmp_path / "policy.msgpack")
    meta = save_policy(file, trained, {"note": "x"})
    assert meta["iteration"] == 1 and meta["note"] == "x"
    config_a, params_a = load_policy(trained)
    config_b, params_b = load_policy(file)
    assert config_a == config_b and same_tree(params_a, params_b)
    # the run's checkpoint also holds optimiser moments, env and LSTM states
    assert os.path.getsize(file) < 0.5 * os.path.getsize(os.path.join(trained, checkpoint.FILENAME))


def test_init_from_takes_the_network_and_refuses_another_model(tmp_path, trained, smoke_trainer):
    _, params = load_policy(trained)
    config = smoke(f"init_from={trained}")
    fresh = smoke_trainer.init(jax.random.PRNGKey(config.seed))
    assert not same_tree(fresh.params, params)
    started = _init_from(config, fresh)
    assert same_tree(started.params, params)
    assert same_tree(started.opt_state, fresh.opt_state) and started.iteration == fresh.iteration
    # a run with init_from trains (one iteration) and records the key in its config
    result = train(config, tmp_path / "b", smoke_trainer, stop_after=1)
    assert result.iterations == 1
    assert f'init_from = "{trained}"' in open(tmp_path / "b" / "config.toml").read()
    with pytest.raises(InputError, match=r"init_from .*another network .*env\.fov"):
        _init_from(dataclasses.replace(config, env=dataclasses.replace(config.env, fov=7)), fresh)
    with pytest.raises(InputError, match="no such checkpoint file"):
        _init_from(smoke(f"init_from={tmp_path / 'missing.msgpack'}"), fresh)


def test_an_unknown_pretrained_name_is_one_line(capsys):
    with pytest.raises(InputError, match=r"pretrained:nope: no such pretrained policy \(shipped: "):
        load_policy("pretrained:nope")
    for bad in ("pretrained:", "pretrained:../x", "pretrained:a/b"):
        with pytest.raises(InputError, match="no such pretrained policy"):
            pretrained.path(bad)
    status = main(["eval", "--checkpoint", "pretrained:nope", "--map", "warehouse_tiny", "--agents", "2", "--steps", "4"])
    assert_one_line_error(status, capsys.readouterr().err, "pretrained:nope", "no such pretrained policy")


CARD_KEYS = {"name", "command", "config", "seed", "agent_steps", "wall_s", "machine", "results"}


def _card_and_policy(name):
    """The card of shipped policy ``name`` and its network, checked to be the card's model."""
    card = pretrained.card(name)
    assert CARD_KEYS <= set(card) and card["name"] == name
    config, params = load_policy(f"pretrained:{name}")
    assert resolve_config("demo", None, [f"{k}={v}" for k, v in card["config"].items()
                                         if k not in ("init_from",)]).model == config.model
    return card, config, params


@pytest.mark.parametrize("name", pretrained.available())
def test_shipped_policy_loads_and_matches_its_card(name):
    card, config, _ = _card_and_policy(name)
    assert card["results"] and card["stages"][-1]["config"] == card["config"]
    assert config.env.num_agents == card["config"]["env.num_agents"]


# The promised policies reproduce their first result in the default suite; the ablations'
# (benchmarks.paper throughput's pretrained:MAP_NAME rows) with the slow tests.
@pytest.mark.parametrize("name", [n if n in pretrained.NAMES else pytest.param(n, marks=pytest.mark.slow)
                                  for n in pretrained.available()])
def test_shipped_policy_card_and_first_result(name):
    """Each shipped policy loads by name and reproduces its card's first (small) result."""
    from env.map_specs import load_map
    from separ_jax.evaluate import Instances, compare_with_expert

    card, config, params = _card_and_policy(name)
    small = card["results"][0]
    instances = Instances(grid_map=load_map(small["map"]), agents=small["agents"], steps=small["steps"],
                          episodes=small["episodes"], seed=small["seed"], task=small["task"])
    report = compare_with_expert(config, params, instances, sampled=False)
    # Same keys, same program: PIBT's numbers are exact; the policy's are float-rounding
    # sensitive across machines (a greedy argmax can flip), hence the tolerance.
    assert report["expert"]["throughput"] == pytest.approx(small["expert_throughput"], rel=1e-6)
    assert report["greedy"]["throughput"] == pytest.approx(small["greedy_throughput"], rel=0.05, abs=0.01)


def test_the_promised_names_are_shipped():
    missing = [n for n in pretrained.NAMES if n not in pretrained.available()]
    assert not missing, f"pretrained policies promised by SPEC §9 but not shipped: {missing}"


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet="ab:0123456789_-./", max_size=30))
def test_eval_spec_parser_raises_only_input_errors(text):
    from separ_jax.pretrained.ship import parse_eval

    try:
        got = parse_eval(text)
    except InputError as e:
        assert "--eval" in str(e)
        return
    assert min(got["agents"], got["steps"], got["episodes"]) > 0 and got["map"] != ""
    assert text.startswith(got["map"] + ":")


@given(st.sampled_from(["warehouse_small", "x.yaml:maze-1", "a:b"]), st.integers(1, 999), st.integers(1, 999),
       st.integers(1, 99), st.sampled_from([None, "mapd", "lmapf"]))
def test_eval_spec_parser_round_trips(map_spec, agents, steps, episodes, task):
    from separ_jax.pretrained.ship import parse_eval

    text = f"{map_spec}:{agents}:{steps}:{episodes}" + (f":{task}" if task else "")
    assert parse_eval(text) == {"map": map_spec, "agents": agents, "steps": steps, "episodes": episodes, "task": task}


def test_cli_init_from_a_missing_policy_is_one_line_and_writes_nothing(capsys, tmp_path):
    out = tmp_path / "run"
    status = main(["train", "--preset", "smoke", "--set", f"init_from={tmp_path / 'none'}", "--out", str(out)])
    assert_one_line_error(status, capsys.readouterr().err, "init_from: ", "none", "no such checkpoint file")
    assert not out.exists()


def test_ship_after_takes_the_shipped_stages_and_refuses_another_start(trained, monkeypatch):
    # --after NAME: a run that started from pretrained:NAME continues NAME's curriculum (NAME's
    # card's stages come first); one that did not is refused with one line naming it.
    from separ_jax.pretrained import ship

    with pytest.raises(InputError, match="--after warehouse_small: .* not pretrained:warehouse_small"):
        ship.earlier_stages("warehouse_small", trained)
    real = ship.stage_facts
    started = lambda d: {**real(d), "config": {**real(d)["config"], "init_from": "pretrained:warehouse_small"}}
    monkeypatch.setattr(ship, "stage_facts", started)
    assert ship.earlier_stages("warehouse_small", trained) == pretrained.card("warehouse_small")["stages"]
