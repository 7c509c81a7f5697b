"""The decoder beyond plain MAT (SPEC §5): bound predecessor tokens and the decoding shield.

Tiny model, fov 5, fixed shapes: every jitted function compiles once per module. Parameters are
drawn at O(1) scale (tests/model_helpers.random_params) so that dependence tests are not vacuous.
"""

from __future__ import annotations

import collections
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from model_helpers import random_params

from env.dynamics import resolve_moves
from env.types import ACTION_DELTAS, NOOP
from separ_jax.model import SeparModel, make_config
from separ_jax.model import geometry as geo
from separ_jax.model.decoding import SHIELDED_LOGIT
from separ_jax.model.geometry import Geometry

B, N, H, W, FOV = 2, 6, 6, 7, 5
BOUND = SeparModel(make_config("tiny", fov=FOV, bind=True))
SHIELDED = SeparModel(make_config("tiny", fov=FOV, bind=True, shield=True))
PLAIN = SeparModel(make_config("tiny", fov=FOV))
TRACES: collections.Counter = collections.Counter()


def counted(name, fn):
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        TRACES[name] += 1
        return fn(*args, **kwargs)
    return wrapped


def decoders(model):
    """Cached (sampling or greedy), teacher-forced on its actions, full recompute; one jit."""

    def run(params, rep, mask, order, key, geometry, greedy):
        cached = model.decode(params, rep, mask, order, key, greedy, geometry)
        tf = model.decode_teacher_forced(params, rep, mask, order, cached.actions, geometry)
        full = model.decode_full_recompute(params, rep, mask, order, key, greedy, geometry)
        return cached, tf, full

    return jax.jit(counted(f"decoders-{id(model)}", run), static_argnames="greedy")


DECODE = {"bound": decoders(BOUND), "shielded": decoders(SHIELDED)}
TEACHER = {name: jax.jit(counted(f"teacher-{name}", m.decode_teacher_forced))
           for name, m in (("bound", BOUND), ("plain", PLAIN))}
PARAMS = {name: jax.eval_shape(m.init, jax.random.PRNGKey(0)) for name, m in
          (("bound", BOUND), ("shielded", SHIELDED), ("plain", PLAIN))}


def random_instance(seed: int, density: float = 0.25, pad: bool = True):
    """(obstacles [H, W], positions [B, N, 2], agent_mask [B, N], order [B, N]) drawn in numpy."""
    rng = np.random.default_rng(seed)
    obstacles = rng.random((H, W)) < density
    free = np.argwhere(~obstacles)
    while len(free) < N:  # keep room for every agent
        obstacles[tuple(np.argwhere(obstacles)[0])] = False
        free = np.argwhere(~obstacles)
    positions = np.stack([free[rng.choice(len(free), N, replace=False)] for _ in range(B)]).astype(np.int32)
    mask = rng.random((B, N)) < 0.8 if pad else np.ones((B, N), bool)
    mask[:, 0] = True
    order = np.stack([rng.permutation(N) for _ in range(B)]).astype(np.int32)
    return obstacles, positions, mask, order


def inputs(name: str, seed: int, pad: bool = True, density: float = 0.25):
    rng = np.random.default_rng(seed + 7)
    params = random_params(PARAMS[name], rng)
    obstacles, positions, mask, order = random_instance(seed, density, pad)
    rep = jnp.asarray(rng.standard_normal((B, N, 32)), jnp.float32)
    geometry = Geometry(positions=jnp.asarray(positions), obstacles=jnp.asarray(obstacles))
    return params, rep, jnp.asarray(mask), jnp.asarray(order), jax.random.PRNGKey(seed), geometry


def close(a, b, tol=1e-5):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=tol, rtol=0)


# ----------------------------------------------------------- cached == teacher forced
@settings(max_examples=6, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**30), greedy=st.booleans(), name=st.sampled_from(["bound", "shielded"]))
def test_cached_decoding_equals_teacher_forced_with_binding_and_shield(seed, greedy, name):
    params, rep, mask, order, key, geometry = inputs(name, seed)
    cached, tf, full = DECODE[name](params, rep, mask, order, key, geometry, greedy=greedy)
    close(tf.log_probs, cached.log_probs)
    close(tf.logits, cached.logits)
    np.testing.assert_array_equal(np.asarray(full.actions), np.asarray(cached.actions))
    close(full.log_probs, cached.log_probs)
    assert np.all(np.asarray(cached.log_probs) > -50)  # never a shielded action


def test_geometry_step_form_equals_parallel_form():
    for seed in range(4):
        obstacles, positions, mask, order = random_instance(seed)
        actions = np.random.default_rng(seed).integers(0, 5, (B, N)).astype(np.int32)
        lay = geo.layout(jnp.asarray(positions), jnp.asarray(obstacles), jnp.asarray(mask), 2)
        feats, allowed = geo.parallel_claims(lay, jnp.asarray(actions), jnp.asarray(mask))
        claims = geo.StepClaims.empty(B, N, H * W)
        for k in range(N):
            f_k, a_k = geo.step_claims(lay, claims, jnp.int32(k))
            np.testing.assert_array_equal(np.asarray(f_k), np.asarray(feats[:, k]))
            np.testing.assert_array_equal(np.asarray(a_k), np.asarray(allowed[:, k]))
            claims = geo.record(lay, claims, jnp.int32(k), jnp.asarray(actions[:, k]), jnp.asarray(mask[:, k]))


# -------------------------------------------------- what agent k's logits depend on
def _corridor_case():
    """An open 6x7 room, index order; agent 3 (k) at (3, 3), predecessor 1 at (3, 4) next to
    it, predecessor 2 far away, successor 4 at (2, 3) next to it, agent 5 and 0 elsewhere."""
    obstacles = np.zeros((H, W), bool)
    positions = np.array([[0, 0], [3, 4], [5, 6], [3, 3], [2, 3], [0, 6]], np.int32)[None].repeat(B, 0)
    order = np.broadcast_to(np.arange(N, dtype=np.int32), (B, N))
    actions = np.array([2, 1, 0, 4, 3, 0], np.int32)[None].repeat(B, 0)  # 1 moves LEFT into k's cell
    return obstacles, positions, order, actions


@pytest.mark.parametrize("name", ["bound", "plain"])
def test_logits_depend_on_a_predecessors_position_and_rep_never_on_a_successors(name):
    params = random_params(PARAMS[name], np.random.default_rng(3))
    obstacles, positions, order, actions = _corridor_case()
    rep = np.random.default_rng(4).standard_normal((B, N, 32)).astype(np.float32)
    mask = jnp.ones((B, N), bool)

    def logits_of(pos, rep_):
        g = Geometry(positions=jnp.asarray(pos), obstacles=jnp.asarray(obstacles))
        return np.asarray(TEACHER[name](params, jnp.asarray(rep_), mask, jnp.asarray(order), jnp.asarray(actions), g).logits)

    k = 3
    base = logits_of(positions, rep)
    moved_pred = positions.copy(); moved_pred[:, 1] = [4, 4]  # still in k's window, claims elsewhere
    other_rep_pred = rep.copy(); other_rep_pred[:, 1] = -rep[:, 1]  # who predecessor 1 is
    moved_succ = positions.copy(); moved_succ[:, 4] = [3, 2]  # successor next to k on the other side
    other_rep_succ = rep.copy(); other_rep_succ[:, 4] = -rep[:, 4]
    np.testing.assert_array_equal(logits_of(moved_succ, rep)[:, k], base[:, k])
    np.testing.assert_array_equal(logits_of(positions, other_rep_succ)[:, k], base[:, k])
    if name == "bound":
        assert np.abs(logits_of(moved_pred, rep)[:, k] - base[:, k]).max() > 1e-3
        assert np.abs(logits_of(positions, other_rep_pred)[:, k] - base[:, k]).max() > 1e-3
    else:  # plain MAT with one decoder block: blind to who its predecessors are and where
        np.testing.assert_array_equal(logits_of(moved_pred, rep)[:, k], base[:, k])
        np.testing.assert_array_equal(logits_of(positions, other_rep_pred)[:, k], base[:, k])


# ----------------------------------------------------------------- the shield's promise
def _has_escape(obstacles, positions, nxt, preds, m, mover_cell):
    r, c = positions[m]
    for a in range(1, 5):
        tr, tc = r + ACTION_DELTAS[a][0], c + ACTION_DELTAS[a][1]
        if not (0 <= tr < H and 0 <= tc < W) or obstacles[tr, tc] or (tr, tc) == tuple(mover_cell):
            continue
        if any(tuple(nxt[j]) == (tr, tc) for j in preds):
            continue
        return True
    return False


def _free_moves(obstacles, positions, nxt, order, k_pos):
    """Moves (1..4) of the agent at decoding position k_pos that no predecessor blocks."""
    agent = order[k_pos]
    r, c = positions[agent]
    preds = order[:k_pos]
    out = []
    for a in range(1, 5):
        tr, tc = r + ACTION_DELTAS[a][0], c + ACTION_DELTAS[a][1]
        if not (0 <= tr < H and 0 <= tc < W) or obstacles[tr, tc]:
            continue
        if any(tuple(nxt[j]) == (tr, tc) for j in preds):
            continue
        if any(tuple(positions[j]) == (tr, tc) and tuple(nxt[j]) == (r, c) for j in preds):
            continue
        later = [m for m in order[k_pos + 1:] if tuple(positions[m]) == (tr, tc)]
        if later and not _has_escape(obstacles, positions, nxt, preds, later[0], (r, c)):
            continue  # pushing an undecided agent that has nowhere to go
        out.append(a)
    return out


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**30), density=st.sampled_from([0.0, 0.2, 0.4]))
def test_shield_leaves_no_conflict_between_agents_it_covered(seed, density):
    params, rep, _, order, key, geometry = inputs("shielded", seed, pad=False, density=density)
    mask = jnp.ones((B, N), bool)
    cached, _, _ = DECODE["shielded"](params, rep, mask, order, key, geometry, greedy=False)
    obstacles = np.asarray(geometry.obstacles)
    for b in range(B):
        pos = np.asarray(geometry.positions[b])
        acts = np.asarray(cached.actions[b])
        ordr = np.asarray(order[b])
        nxt = pos + ACTION_DELTAS[acts]
        assert all(0 <= r < H and 0 <= c < W and not obstacles[r, c] for r, c in nxt)  # no obstacle move
        fallback = set()
        for kp in range(N):
            i = ordr[kp]
            pushed = any(tuple(nxt[j]) == tuple(pos[i]) for j in ordr[:kp])
            if pushed:
                if _free_moves(obstacles, pos, nxt, ordr, kp):
                    assert acts[i] != NOOP, "a pushed agent with a free move stayed"
                else:
                    fallback.add(i)  # no escape: it stays, the environment blocks the pusher
        for kp in range(N):
            for kq in range(kp + 1, N):
                i, j = ordr[kp], ordr[kq]
                vertex = tuple(nxt[i]) == tuple(nxt[j])
                swap = tuple(nxt[i]) == tuple(pos[j]) and tuple(nxt[j]) == tuple(pos[i]) and acts[i] != NOOP
                if vertex or swap:
                    assert j in fallback, (b, i, j, acts, pos)
        # Executed by the environment: only pushes with no escape are blocked, and they are counted.
        _, blocked = resolve_moves(jnp.asarray(pos), jnp.asarray(acts), jnp.asarray(obstacles))
        if not fallback:
            assert not np.any(np.asarray(blocked))


def test_shielded_logits_are_finite_and_masked_moves_get_no_probability():
    params, rep, mask, order, key, geometry = inputs("shielded", 11, density=0.4)
    cached, tf, _ = DECODE["shielded"](params, rep, mask, order, key, geometry, greedy=True)
    logits = np.asarray(tf.logits)
    assert np.all(np.isfinite(logits))
    masked = logits <= SHIELDED_LOGIT / 2
    assert masked.any()  # the instance is dense enough to mask something
    probs = np.asarray(jax.nn.softmax(tf.logits, axis=-1))
    assert np.all(probs[masked] == 0.0)


def test_pibt_labels_pass_the_shield_in_any_order():
    """PIBT's joint action is conflict-free, so the shield never masks a label (BC stays finite)."""
    from env.environment import Environment
    from env.map_specs import load_map
    from env.types import EnvConfig
    from experts import pibt

    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=8, max_steps=16))
    plan = jax.jit(jax.vmap(pibt.plan, in_axes=(None, 0, 0)))
    for seed in range(3):
        keys = jax.random.split(jax.random.PRNGKey(seed), 4)
        states = jax.vmap(env.reset)(keys)
        expert = jax.vmap(pibt.init, in_axes=(0, None))(keys, 8)
        for _ in range(6):
            labels, _ = plan(env.params, states, expert)
            for order in (np.broadcast_to(np.arange(8), (4, 8)),
                          np.stack([np.random.default_rng(seed + t).permutation(8) for t in range(4)])):
                order = jnp.asarray(order, jnp.int32)
                from separ_jax.model.order import to_positions
                real = jnp.ones((4, 8), bool)
                lay = geo.layout(to_positions(states.positions, order), env.params.obstacles, real, 2)
                _, allowed = geo.parallel_claims(lay, to_positions(labels, order), real)
                chosen = jnp.take_along_axis(allowed, to_positions(labels, order)[..., None], -1)
                assert bool(jnp.all(chosen))
            states = jax.vmap(env.step, in_axes=(0, 0, 0))(keys, states, labels)[0]


def test_decoding_compiles_once_per_shape():
    for seed in range(3):
        for name in ("bound", "shielded"):
            params, rep, mask, order, key, geometry = inputs(name, 1000 + seed)
            DECODE[name](params, rep, mask, order, key, geometry, greedy=False)
    assert all(v <= 2 for k, v in TRACES.items() if k.startswith("decoders")), TRACES  # greedy and not


def test_bound_model_needs_geometry():
    params, rep, mask, order, key, _ = inputs("bound", 0)
    with pytest.raises(ValueError, match="geometry"):
        BOUND.decode(params, rep, mask, order, key, False, None)


def test_commit_order_policy_decodes_in_pibts_commit_order_and_labels_with_its_plan():
    from env.environment import Environment
    from env.map_specs import load_map
    from env.observation import make_observation_tables, observe_batch
    from env.types import EnvConfig
    from experts import pibt
    from experts.registry import make_teacher
    from separ_jax.policy import Labelled, SeparPolicy, decoding_order

    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=8, max_steps=16))
    tables = make_observation_tables(env)
    model = SeparModel(make_config("tiny", fov=FOV, bind=True, shield=True))
    policy = Labelled(SeparPolicy(model, 8, FOV, order="commit", mode="expert"), make_teacher("pibt", env))
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    states = jax.vmap(env.reset)(keys)
    pstate = policy.init(keys)
    params = model.init(jax.random.PRNGKey(0))
    obs = observe_batch(env.params, states, tables, FOV)
    actions, _, extras = jax.jit(policy.act)(params, env.params, states, obs, pstate, jax.random.split(keys[0], 2))
    labels, commit, _ = jax.vmap(pibt.plan_with_order, in_axes=(None, 0, 0))(env.params, states, pstate.inner.expert)
    np.testing.assert_array_equal(np.asarray(extras["order"]), np.asarray(commit))
    np.testing.assert_array_equal(np.asarray(extras["expert_actions"]), np.asarray(labels))
    np.testing.assert_array_equal(np.asarray(actions), np.asarray(labels))
    assert all(sorted(row) == list(range(8)) for row in np.asarray(commit))
    with pytest.raises(ValueError, match="commit_order"):
        decoding_order("commit", keys[0], env.params, states, pstate.inner.expert)
