"""The planner registry (experts/registry.py), the one teacher mechanism (separ_jax.policy.Labelled)
and policy files that load from the model config alone (separ_jax.policy_io)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cli_helpers import assert_one_line_error, run_cli
from env.environment import Environment
from env.map_specs import load_map
from env.maps import parse_pogema_string
from env.observation import make_observation_tables
from env.rollout import make_evaluation
from env.types import EnvConfig
from experts import registry
from experts.registry import PlannerSpec, make_policy, make_teacher, planner_spec
from test_pibt import CORRIDORS  # the map the recorded labels were taken on

LABELS = os.path.join(os.path.dirname(__file__), "data", "teacher_labels.npz")



@dataclasses.dataclass(frozen=True)
class StayPolicy:
    """A toy planner: every agent stays. Counts its steps in its state."""

    num_agents: int
    observation_fov: None = None

    def init(self, keys):
        return jnp.zeros((keys.shape[0],), jnp.int32)

    def act(self, params, env_params, env_states, obs, state, keys, params_axis=None):
        return jnp.zeros((state.shape[0], self.num_agents), jnp.int32), state + 1, {}


@pytest.fixture
def toy():
    spec = registry.register(PlannerSpec("toy_stay", lambda env: StayPolicy(env.num_agents), tasks=("mapf", "lmapf"),
                                         teacher=True, needs_distances=False, summary="every agent stays"))
    yield spec
    registry.unregister("toy_stay")


def test_a_toy_planner_registered_here_is_a_policy_a_teacher_and_a_rollout(toy, capsys):
    from separ_jax.commands.eval import _policy_choices
    from separ_jax.config import resolve_config

    assert "toy_stay" in _policy_choices()
    assert resolve_config("smoke", None, ["env.task=mapf", "loss.expert=toy_stay"]).loss.expert == "toy_stay"
    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=3, max_steps=5, task="mapf"))
    metrics, done, positions = make_evaluation(env, make_policy("toy_stay", env), emit=lambda s: s.state.positions)(
        None, env.params, None, jax.random.split(jax.random.key(0), 2))
    assert np.all(np.asarray(positions) == np.asarray(positions)[:1])  # nobody moved
    assert np.all(np.asarray(metrics["collisions"]) == 0)
    status, out, err = run_cli(capsys, "eval", "--policy", "toy_stay", "--map", "warehouse_tiny", "--agents", "2",
                               "--steps", "3", "--task", "lmapf", "--json")
    assert status == 0 and '"policy": "toy_stay"' in out
    status, _, err = run_cli(capsys, "eval", "--policy", "toy_stay", "--map", "warehouse_tiny", "--agents", "2",
                             "--steps", "3", "--task", "mapd")
    assert_one_line_error(status, err, "planner toy_stay does not support task mapd", "(it supports: mapf, lmapf)")


def test_every_name_list_reads_the_registry():
    from separ_jax.commands.eval import _policy_choices as eval_choices
    from separ_jax.commands.render import _policy_choices as render_choices
    from separ_jax.config import CHOICES

    planners = registry.names()
    assert set(planners) >= {"pibt", "pibt_swap", "lacam", "random"}
    assert list(eval_choices()) == list(render_choices()) == list(registry.names(aliases=True))
    assert list(CHOICES["loss.expert"]) == [n for n in planners if planner_spec(n).teacher]
    assert "random" not in CHOICES["loss.expert"]  # random cannot label
    assert planner_spec("expert") is planner_spec("pibt")
    assert planner_spec("lacam").tasks == ("mapf", "lmapf")
    assert planner_spec("lacam").budgets["iterations"] == 4096 and planner_spec("lacam").teacher_options["iterations"] == 512


def test_a_task_a_planner_does_not_support_is_one_line(capsys):
    from env.errors import InputError

    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=2, task="mapd"))
    with pytest.raises(InputError, match=r"planner lacam does not support task mapd \(it supports: mapf, lmapf\)"):
        make_policy("lacam", env)
    with pytest.raises(InputError, match="cannot label states as a BC teacher"):
        make_teacher("random", env)
    with pytest.raises(InputError, match="not registered"):
        planner_spec("cbs")
    for command in (["eval"], ["render", "--out", "x.gif"]):
        status, _, err = run_cli(capsys, *command, "--policy", "lacam", "--map", "warehouse_tiny", "--agents", "2",
                                 "--steps", "3", "--task", "mapd")
        assert_one_line_error(status, err, "--policy planner lacam does not support task mapd", "mapf, lmapf")


def test_budgets_come_from_the_spec_and_options_override_them():
    env = Environment(parse_pogema_string(CORRIDORS, name="corridors"), EnvConfig(num_agents=4, max_steps=50, task="mapf"))
    lacam_policy = make_policy("lacam", env)
    assert lacam_policy.config.max_iterations == 4096 and lacam_policy.config.horizon == 50
    assert lacam_policy.replan_every == 0  # one-shot: one search
    assert make_policy("lacam", env, iterations=64).config.max_nodes == 64
    teacher = make_teacher("lacam", env)
    assert teacher.replan_off_plan and teacher.replan_every == 16 and teacher.config.max_iterations == 512
    assert teacher.config.max_length == 50 and teacher.config.horizon == 0


def _labelled_rollout(map_name: str, expert: str, task: str, n: int, order: str):
    from separ_jax.model.api import SeparModel
    from separ_jax.model.config import make_config
    from separ_jax.policy import Labelled, SeparPolicy

    grid = load_map(map_name) if map_name != "corridors" else parse_pogema_string(CORRIDORS, name="corridors")
    env = Environment(grid, EnvConfig(num_agents=n, max_steps=24, task=task))
    model = SeparModel(make_config("tiny", fov=5))
    params = model.init(jax.random.PRNGKey(0), n)
    policy = Labelled(SeparPolicy(model, n, 5, order=order, mode="sample"), make_teacher(expert, env))
    emit = lambda s: (s.state.positions, s.actions, s.extras["expert_actions"])
    keys = jax.random.split(jax.random.PRNGKey(11), 2)
    _, _, out = make_evaluation(env, policy, emit=emit)(params, env.params, make_observation_tables(env), keys)
    return [np.asarray(x) for x in out]


# The labels were recorded on the same rollouts by SeparPolicy(labels=True, expert=...) and the
# LaCAM labeller that Labelled replaced; the same states must get the same labels.
SETTINGS = [("corridors", "pibt_swap", "lmapf", 14, "index"), ("warehouse_tiny", "pibt", "mapd", 6, "commit")]
SLOW_SETTINGS = [("warehouse_tiny", "pibt", "mapd", 6, "index"), ("warehouse_tiny", "pibt_swap", "mapd", 6, "commit"),
                 ("corridors", "pibt", "lmapf", 14, "index"), ("corridors", "pibt", "lmapf", 14, "commit"),
                 ("corridors", "pibt_swap", "lmapf", 14, "commit"), ("corridors", "lacam", "lmapf", 14, "index"),
                 ("corridors", "lacam", "lmapf", 14, "commit")]


@pytest.mark.parametrize("setting", SETTINGS + [pytest.param(s, marks=pytest.mark.slow) for s in SLOW_SETTINGS],
                         ids=lambda s: "-".join(map(str, s)))
def test_labelled_gives_the_recorded_labels_on_the_same_states(setting):
    map_name, expert, task, n, order = setting
    recorded = np.load(LABELS)
    name = f"{map_name}_{expert}_{order}"
    positions, actions, labels = _labelled_rollout(*setting)
    np.testing.assert_array_equal(positions, recorded[f"{name}_positions"])
    np.testing.assert_array_equal(actions, recorded[f"{name}_actions"])
    np.testing.assert_array_equal(labels, recorded[f"{name}_labels"])


def test_the_recorded_labels_tell_the_teachers_apart():
    recorded = np.load(LABELS)
    assert (recorded["corridors_pibt_index_labels"] != recorded["corridors_pibt_swap_index_labels"]).any()
    assert (recorded["corridors_pibt_index_labels"] != recorded["corridors_lacam_index_labels"]).any()


def test_loading_a_shipped_policy_builds_no_environment_and_no_trainer(monkeypatch):
    from separ_jax import policy_io, train

    def refuse(*args, **kwargs):
        raise AssertionError("loading a policy built an environment or a trainer")

    monkeypatch.setattr(Environment, "__init__", refuse)
    monkeypatch.setattr(train.Trainer, "__init__", refuse)
    config, params = policy_io.load_policy("pretrained:warehouse_small")
    assert config.env.map == "warehouse_small" and jax.tree.leaves(params)


def test_policy_io_imports_neither_the_driver_nor_the_trainer():
    code = ("import sys, separ_jax.policy_io, separ_jax.pretrained; "
            "bad = [m for m in ('separ_jax.driver', 'separ_jax.train', 'env.environment') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_training_checkpoints_ends_are_its_parameters_and_value_moments(tmp_path):
    from env.errors import InputError
    from separ_jax import checkpoint

    tree = {"a_params": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}, "m_middle": np.zeros(4, np.int32),
            "z_stats": (np.float32(1.5), np.float32(2.5))}
    path = str(tmp_path / "c.msgpack")
    checkpoint.save(path, tree, {"iteration": 1})
    head = {"w": jax.ShapeDtypeStruct((2, 3), jnp.float32)}
    tail = (jax.ShapeDtypeStruct((), jnp.float32),) * 2
    params, stats, meta = checkpoint.load_ends(path, head, tail)
    np.testing.assert_array_equal(params["w"], tree["a_params"]["w"])
    assert [float(x) for x in stats] == [1.5, 2.5] and meta == {"iteration": 1}
    assert checkpoint.load_ends(path, head)[1] is None
    with pytest.raises(InputError, match="is int32"):
        checkpoint.load_ends(path, head, (jax.ShapeDtypeStruct((4,), jnp.float32),) + tail)
