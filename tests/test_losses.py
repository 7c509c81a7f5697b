"""Pure losses (separ_jax/losses.py): known answers computed by hand / in plain Python, and bit
exactness against verbatim copies of the code they replace (``Trainer._advantages`` and the loss
expressions of ``Trainer._loss`` in the pre-refactor separ_jax/train.py)."""

from __future__ import annotations

import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from separ_jax.losses import (
    bc_loss,
    entropy_bonus,
    gae,
    joint_advantage,
    label_log_probs,
    negative_log_likelihood,
    normalize,
    ppo_loss,
    value_loss,
)
from model_helpers import random_params
from separ_jax.model import SeparModel, make_config


def exact(a, b):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ------------------------------------------------------------------------------ 1. GAE
def gae_loop(rewards, values, last_values, terminated, truncated, final_values, gamma, lam):
    """Plain-Python GAE (float64, no jax), one (env, agent) sequence at a time, backwards."""
    t_len, b_len, n_len = len(rewards), len(rewards[0]), len(rewards[0][0])
    adv = [[[0.0] * n_len for _ in range(b_len)] for _ in range(t_len)]
    for b in range(b_len):
        for i in range(n_len):
            acc = 0.0
            for t in reversed(range(t_len)):
                nxt = last_values[b][i] if t == t_len - 1 else values[t + 1][b][i]
                if truncated[t][b]:  # the episode goes on beyond the time limit: V(final state)
                    nxt = final_values[t][b][i]
                bootstrap = 0.0 if terminated[t][b] else gamma * nxt
                delta = rewards[t][b][i] + bootstrap - values[t][b][i]
                cut = terminated[t][b] or truncated[t][b]  # next step is another episode
                acc = delta + (0.0 if cut else gamma * lam * acc)
                adv[t][b][i] = acc
    return adv


def gae_case():
    """T=6, B=3, N=2. env 0: terminates at t=1 and is truncated at t=4; env 1: truncated at
    t=2; env 2: terminated AND truncated at t=3 (termination wins: no bootstrap)."""
    rng = np.random.default_rng(0)
    t_len, b_len, n_len = 6, 3, 2
    rewards = rng.normal(size=(t_len, b_len, n_len)).round(2).astype(np.float32)
    values = rng.normal(size=(t_len, b_len, n_len)).round(2).astype(np.float32)
    last = rng.normal(size=(b_len, n_len)).round(2).astype(np.float32)
    term = np.zeros((t_len, b_len), bool)
    trunc = np.zeros((t_len, b_len), bool)
    term[1, 0] = trunc[4, 0] = trunc[2, 1] = term[3, 2] = trunc[3, 2] = True
    finals = np.zeros((t_len, b_len, n_len), np.float32)
    finals[trunc] = rng.normal(size=(int(trunc.sum()), n_len)).round(2) + 10.0  # clearly visible
    return rewards, values, last, term, trunc, finals


def test_gae_matches_a_python_loop_with_termination_and_truncation():
    rewards, values, last, term, trunc, finals = gae_case()
    gamma, lam = 0.9, 0.8
    adv, ret = gae(*map(jnp.asarray, (rewards, values, last, term, trunc, finals)), gamma, lam)
    want = np.array(gae_loop(rewards.tolist(), values.tolist(), last.tolist(), term.tolist(),
                             trunc.tolist(), finals.tolist(), gamma, lam))
    assert adv.shape == ret.shape == rewards.shape and adv.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(adv), want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), want + values, rtol=0, atol=1e-5)

    a, r, v, f = np.asarray(adv), rewards.astype(np.float64), values, finals
    # Terminal step: no bootstrap and the recursion is cut -> A = r - V.
    np.testing.assert_allclose(a[1, 0], r[1, 0] - v[1, 0], atol=1e-6)
    np.testing.assert_allclose(a[3, 2], r[3, 2] - v[3, 2], atol=1e-6)  # terminated + truncated
    # Truncated step: bootstrap from V(true final state), not from the next (reset) step's V,
    # and the recursion is cut -> A = r + gamma V_final - V.
    np.testing.assert_allclose(a[4, 0], r[4, 0] + gamma * f[4, 0] - v[4, 0], atol=1e-5)
    np.testing.assert_allclose(a[2, 1], r[2, 1] + gamma * f[2, 1] - v[2, 1], atol=1e-5)
    # Last step of an unfinished episode: bootstrap from last_values.
    np.testing.assert_allclose(a[5, 1], r[5, 1] + gamma * last[1] - v[5, 1], atol=1e-5)
    # One step before a cut: a one-step recursion over the cut step's advantage.
    d0 = r[0, 0] + gamma * v[1, 0] - v[0, 0]
    np.testing.assert_allclose(a[0, 0], d0 + gamma * lam * a[1, 0], atol=1e-5)


def test_gae_without_episode_ends_is_discounted_td_sum():
    # T=3, one env, one agent, no ends: A_t = sum_k (gamma lam)^k delta_{t+k}.
    r = jnp.array([1.0, 0.0, 2.0]).reshape(3, 1, 1)
    v = jnp.array([0.5, 1.0, -1.0]).reshape(3, 1, 1)
    last = jnp.array([[3.0]])
    no = jnp.zeros((3, 1), bool)
    g, l = 0.5, 0.5
    adv, ret = gae(r, v, last, no, no, jnp.zeros_like(v), g, l)
    d = [1.0 + g * 1.0 - 0.5, 0.0 + g * -1.0 - 1.0, 2.0 + g * 3.0 - -1.0]  # 1.0, -1.5, 4.5
    want = [d[0] + g * l * d[1] + (g * l) ** 2 * d[2], d[1] + g * l * d[2], d[2]]  # 0.9, -0.375, 4.5
    np.testing.assert_allclose(np.asarray(adv).ravel(), want, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ret).ravel(), np.add(want, [0.5, 1.0, -1.0]), atol=1e-6)


# ------------------------------------------------------------------------------ 2. PPO
CLIP = 0.2
RATIOS = np.array([0.5, 1.1, 1.5])  # below 1 - eps, inside the band, above 1 + eps


def test_clipped_surrogate_known_answers_per_agent_advantages():
    # Six (ratio, advantage) pairs, [T=1, B=1, N=6]; old log-probs arbitrary.
    ratio = np.array([0.5, 0.5, 1.1, 1.1, 1.5, 1.5])
    adv = np.array([1.0, -1.0, 2.0, -2.0, 1.0, -1.0])
    # min(r A, clip(r) A) by hand:
    #   r=.5,A=+1: min(.5, .8)=.5     r=.5,A=-1: min(-.5,-.8)=-.8   (clipped)
    #   r=1.1,A=±2: ±2.2 (inside the band, no clipping)
    #   r=1.5,A=+1: min(1.5,1.2)=1.2 (clipped)   r=1.5,A=-1: min(-1.5,-1.2)=-1.5
    objective = [0.5, -0.8, 2.2, -2.2, 1.2, -1.5]
    old = np.array([-1.0, -0.3, -2.0, -1.6, -0.7, -1.2], np.float32)
    new = (old + np.log(ratio)).astype(np.float32)
    shape = (1, 1, 6)
    f = lambda lp: ppo_loss(lp, jnp.asarray(old).reshape(shape), jnp.asarray(adv, jnp.float32).reshape(shape), CLIP)
    (loss, stats), grad = jax.value_and_grad(f, has_aux=True)(jnp.asarray(new).reshape(shape))
    np.testing.assert_allclose(float(loss), -sum(objective) / 6, atol=1e-6)  # = 0.1
    np.testing.assert_allclose(float(stats["approx_kl"]), -np.log(ratio).mean(), atol=1e-6)
    np.testing.assert_allclose(float(stats["clip_frac"]), 4 / 6, atol=1e-7)
    np.testing.assert_allclose(float(stats["ratio_max_dev"]), 0.5, atol=1e-6)
    # d loss / d log pi = -r A / n where the unclipped term is the minimum, 0 where the clipped
    # (constant) one is: no incentive to push a ratio further out of the band.
    want_grad = [-0.5 * 1 / 6, 0.0, -1.1 * 2 / 6, 1.1 * 2 / 6, 0.0, 1.5 / 6]
    np.testing.assert_allclose(np.asarray(grad).ravel(), want_grad, atol=1e-6)


def test_clipped_surrogate_joint_advantage_broadcasts_over_agents():
    # [T=1, B=2, N=3], each env's (joint) advantage [T, B, 1] weights all its agents' ratios.
    old = np.zeros((1, 2, 3), np.float32)
    new = np.log(np.stack([RATIOS, RATIOS]))[None].astype(np.float32)
    adv = jnp.array([1.0, -1.0]).reshape(1, 2, 1)
    loss, stats = ppo_loss(jnp.asarray(new), jnp.asarray(old), adv, CLIP)
    # env 0 (A=+1): .5, 1.1, 1.2; env 1 (A=-1): -.8, -1.1, -1.5 -> mean -0.1.
    np.testing.assert_allclose(float(loss), 0.1, atol=1e-6)
    np.testing.assert_allclose(float(stats["clip_frac"]), 4 / 6, atol=1e-7)
    np.testing.assert_allclose(float(stats["approx_kl"]), -np.log(RATIOS).mean(), atol=1e-6)
    np.testing.assert_allclose(float(stats["ratio_max_dev"]), 0.5, atol=1e-6)


def test_ratio_one_gives_zero_stats_and_minus_mean_advantage():
    lp = jnp.array([[[-1.0, -2.0]]])
    loss, stats = ppo_loss(lp, lp, jnp.array([[[3.0]]]), CLIP)
    assert float(loss) == -3.0
    assert float(stats["approx_kl"]) == float(stats["clip_frac"]) == float(stats["ratio_max_dev"]) == 0.0


# ------------------------------------------------------------------------------- 3. BC
def test_bc_cross_entropy_known_answer():
    logits = np.array([[1.0, 2.0, 3.0, 0.0, -1.0], [0.0, 0.0, 0.0, 0.0, 0.0], [5.0, 0.0, 0.0, 0.0, 0.0]], np.float32)
    labels = np.array([2, 1, 0])
    # -log softmax(x)[y] = logsumexp(x) - x[y]
    ce = [math.log(math.e + math.e ** 2 + math.e ** 3 + 1 + math.e ** -1) - 3.0,
          math.log(5.0),
          math.log(math.e ** 5 + 4) - 5.0]
    np.testing.assert_allclose(float(bc_loss(jnp.asarray(logits), jnp.asarray(labels))), np.mean(ce), atol=1e-6)
    np.testing.assert_allclose(np.asarray(label_log_probs(jnp.asarray(logits), jnp.asarray(labels))), np.negative(ce), atol=1e-6)
    # Masked: the mean over the True positions only.
    mask = jnp.array([True, False, True])
    np.testing.assert_allclose(float(bc_loss(jnp.asarray(logits), jnp.asarray(labels), mask)), (ce[0] + ce[2]) / 2, atol=1e-6)
    assert float(bc_loss(jnp.asarray(logits), jnp.asarray(labels), jnp.zeros(3, bool))) == 0.0
    # Leading axes [T, B, N, A] are fine.
    assert bc_loss(jnp.zeros((2, 3, 4, 5)), jnp.zeros((2, 3, 4), jnp.int32)).shape == ()
    # The trainer's path from the decoder's label log-probs is the same cross-entropy.
    lp = label_log_probs(jnp.asarray(logits), jnp.asarray(labels))
    np.testing.assert_allclose(float(negative_log_likelihood(lp)), np.mean(ce), atol=1e-6)
    np.testing.assert_allclose(float(negative_log_likelihood(lp, mask)), (ce[0] + ce[2]) / 2, atol=1e-6)


# ------------------------------------------------------------------------ 4. value loss
@pytest.mark.parametrize("delta", [1.0, 2.0])
def test_value_loss_is_huber(delta):
    values = np.array([0.5, -3.0, 2.0, 1.0], np.float32)
    returns = np.array([0.0, 0.0, 0.5, 1.0], np.float32)
    def huber(e):
        e = abs(e)
        return 0.5 * e * e if e <= delta else 0.5 * delta * delta + delta * (e - delta)
    # delta=1: .125, 2.5 (linear), 1.0 (linear), 0 -> 3.625/4;  delta=2: .125, 4.0, 1.125, 0
    want = np.mean([huber(v - r) for v, r in zip(values, returns)])
    np.testing.assert_allclose(float(value_loss(jnp.asarray(values), jnp.asarray(returns), delta)), want, atol=1e-6)
    assert float(entropy_bonus(jnp.array([1.0, 2.0, 4.5]))) == 2.5


# ------------------------------------------------------------------- 5. joint advantage
def test_joint_advantage_mean_over_agents_then_normalised():
    # [T=2, B=2, N=2]; agent means 1, 3, 5, 7 -> batch mean 4, population std sqrt(5).
    adv = jnp.array([[[0.0, 2.0], [2.0, 4.0]], [[4.0, 6.0], [10.0, 4.0]]])
    got = joint_advantage(adv)
    assert got.shape == (2, 2)
    np.testing.assert_allclose(np.asarray(got), np.array([[-3, -1], [1, 3]]) / math.sqrt(5), atol=1e-6)
    # A constant batch has std 0: the epsilon gives zeros, not NaN.
    exact(normalize(jnp.full((3, 2), 7.0)), np.zeros((3, 2), np.float32))


# ------------------------------------------------- 6. bit exactness vs the replaced code
# Verbatim copies of the pre-refactor separ_jax/train.py (HEAD before the losses module):
# ``Trainer._advantages`` and the loss expressions of ``Trainer._loss``.
class _OldTrainer:
    def __init__(self, gamma, gae_lambda):
        self.config = types.SimpleNamespace(ppo=types.SimpleNamespace(gamma=gamma, gae_lambda=gae_lambda))

    def _advantages(self, traj, last_values: jax.Array):
        """Per-agent GAE ``[T, B, N]`` and returns; joint advantage ``[T, B]``."""
        gamma, lam = self.config.ppo.gamma, self.config.ppo.gae_lambda
        next_values = jnp.concatenate([traj.values[1:], last_values[None]], axis=0)
        next_values = jnp.where(traj.truncated[..., None], traj.final_values, next_values)
        not_terminal = 1.0 - traj.terminated[..., None].astype(jnp.float32)
        continues = 1.0 - (traj.terminated | traj.truncated)[..., None].astype(jnp.float32)
        deltas = traj.rewards + gamma * next_values * not_terminal - traj.values

        def back(acc, xs):
            delta, cont = xs
            acc = delta + gamma * lam * cont * acc
            return acc, acc

        _, adv = jax.lax.scan(back, jnp.zeros_like(last_values), (deltas, continues), reverse=True)
        returns = adv + traj.values
        joint = jnp.mean(adv, axis=-1)
        joint = (joint - joint.mean()) / (joint.std() + 1e-8)
        return joint, returns


def old_loss_terms(ppo, loss_cfg, bc_weight, traj, joint_adv, returns, values, logp, entropy, logp_expert):
    """The arithmetic of the old ``Trainer._loss`` after its network passes (verbatim)."""
    use_rl = loss_cfg.rl_weight > 0
    ratio = jnp.exp(logp - traj.log_probs)
    adv = joint_adv[..., None]
    surrogate = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - ppo.clip, 1.0 + ppo.clip) * adv))
    value_loss = jnp.mean(optax.huber_loss(values, returns, delta=ppo.huber_delta))
    mean_entropy = jnp.mean(entropy)
    rl = surrogate + ppo.value_coef * value_loss - ppo.entropy_coef * mean_entropy
    bc_terms = [-jnp.mean(logp_expert)]
    bc = sum(bc_terms) / len(bc_terms)
    total = (loss_cfg.rl_weight * rl if use_rl else 0.0) + bc_weight * bc
    stats = {
        "loss": total, "policy_loss": surrogate, "value_loss": value_loss, "entropy": mean_entropy, "bc_loss": bc,
        "approx_kl": jnp.mean(traj.log_probs - logp), "clip_frac": jnp.mean(jnp.abs(ratio - 1.0) > ppo.clip),
        "ratio_max_dev": jnp.max(jnp.abs(ratio - 1.0)),
    }
    return total, stats


PPO = types.SimpleNamespace(clip=0.2, huber_delta=10.0, value_coef=0.5, entropy_coef=0.01)
LOSS = types.SimpleNamespace(rl_weight=1.0)
GAMMA, LAM = 0.99, 0.95


def new_loss_terms(ppo, loss_cfg, bc_weight, traj, joint_adv, returns, values, logp, entropy, logp_expert):
    """The same, composed from separ_jax.losses the way the new trainer does."""
    surrogate, ppo_stats = ppo_loss(logp, traj.log_probs, joint_adv[..., None], ppo.clip)
    v_loss = value_loss(values, returns, ppo.huber_delta)
    mean_entropy = entropy_bonus(entropy)
    rl = surrogate + ppo.value_coef * v_loss - ppo.entropy_coef * mean_entropy
    bc = -jnp.mean(logp_expert)
    bc = sum([bc]) / 1  # the old code's `sum(bc_terms) / len(bc_terms)` (0 + bc, / 1)
    total = loss_cfg.rl_weight * rl + bc_weight * bc
    stats = {"loss": total, "policy_loss": surrogate, "value_loss": v_loss, "entropy": mean_entropy, "bc_loss": bc,
             **ppo_stats}
    return total, stats


def random_rollout(seed, t_len=8, b_len=4, n_len=3):
    rng = np.random.default_rng(seed)
    f32 = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
    term = rng.random((t_len, b_len)) < 0.1
    trunc = rng.random((t_len, b_len)) < 0.1
    finals = np.where(trunc[..., None], rng.normal(size=(t_len, b_len, n_len)), 0.0).astype(np.float32)
    traj = types.SimpleNamespace(rewards=f32(t_len, b_len, n_len), values=f32(t_len, b_len, n_len),
                                 terminated=jnp.asarray(term), truncated=jnp.asarray(trunc),
                                 final_values=jnp.asarray(finals),
                                 log_probs=jnp.asarray(-rng.random((t_len, b_len, n_len)) * 2, jnp.float32))
    return traj, f32(b_len, n_len), rng


def _gae_old(rewards, values, last, term, trunc, finals):
    traj = types.SimpleNamespace(rewards=rewards, values=values, terminated=term, truncated=trunc, final_values=finals)
    return _OldTrainer(GAMMA, LAM)._advantages(traj, last)


def _gae_new(rewards, values, last, term, trunc, finals):
    adv, returns = gae(rewards, values, last, term, trunc, finals, GAMMA, LAM)
    return joint_advantage(adv), returns


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_and_joint_advantage_are_bit_exact_with_the_old_code(seed):
    traj, last, _ = random_rollout(seed)
    args = (traj.rewards, traj.values, last, traj.terminated, traj.truncated, traj.final_values)
    for wrap in (lambda f: f, jax.jit):
        (j_old, r_old), (j_new, r_new) = wrap(_gae_old)(*args), wrap(_gae_new)(*args)
        exact(j_new, j_old)
        exact(r_new, r_old)
    # Same program, equation for equation (so it also fuses/compiles the same inside the trainer).
    assert str(jax.make_jaxpr(_gae_new)(*args)) == str(jax.make_jaxpr(_gae_old)(*args))


@pytest.mark.parametrize("seed", [0, 1])
def test_loss_terms_and_gradients_are_bit_exact_with_the_old_code(seed):
    traj, last, rng = random_rollout(seed)
    joint, returns = _gae_old(traj.rewards, traj.values, last, traj.terminated, traj.truncated, traj.final_values)
    shape = traj.rewards.shape
    # "Current" network outputs: log-probs near the behaviour ones (ratios in and out of the band).
    logp = traj.log_probs + jnp.asarray(rng.normal(scale=0.3, size=shape), jnp.float32)
    values = traj.values + jnp.asarray(rng.normal(scale=5.0, size=shape), jnp.float32)  # some |err| > delta
    entropy = jnp.asarray(rng.random(shape) * 1.6, jnp.float32)
    logp_expert = jnp.asarray(-rng.random(shape) * 3, jnp.float32)
    bc_weight = jnp.float32(0.37)

    def run(fn):
        def f(values, logp, entropy, logp_expert):
            return fn(PPO, LOSS, bc_weight, traj, joint, returns, values, logp, entropy, logp_expert)
        return jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2, 3), has_aux=True))(values, logp, entropy, logp_expert)

    (tot_old, st_old), g_old = run(old_loss_terms)
    (tot_new, st_new), g_new = run(new_loss_terms)
    exact(tot_new, tot_old)
    assert set(st_new) == set(st_old)
    for k in st_old:
        exact(st_new[k], st_old[k])
    for a, b in zip(g_new, g_old):
        exact(a, b)
    assert 0.0 < float(st_old["clip_frac"]) < 1.0  # the case really exercises both branches


# --------------------------------------- BC from logits == -mean(teacher-forced log-probs)
FOV, A = 5, 5
MODEL = SeparModel(make_config("tiny", fov=FOV))


def o1_params(seed):
    """MODEL's parameters redrawn at O(1) scale (the logits must not be nearly uniform for this
    comparison to mean anything): :func:`model_helpers.random_params`."""
    return random_params(jax.eval_shape(MODEL.init, jax.random.PRNGKey(0)), np.random.default_rng(seed))


def teacher_forced_case(seed, t_len=3, b_len=2, n_len=4):
    rng = np.random.default_rng(seed)
    rep = jnp.asarray(rng.standard_normal((t_len * b_len, n_len, MODEL.config.d_model)), jnp.float32)
    order = jnp.asarray(np.stack([rng.permutation(n_len) for _ in range(t_len * b_len)]), jnp.int32)
    actions = jnp.asarray(rng.integers(0, A, (t_len, b_len, n_len)), jnp.int32)
    return o1_params(seed), rep, order, actions


def _teacher_forced_bc(loss_of):
    """A jitted ``(params, rep, order, actions [T, B, N]) -> (loss, grads)`` of one teacher-forced
    decoder pass, with ``loss_of(dec, actions)`` turning its output into the BC loss."""

    @jax.jit
    def value_and_grad(params, rep, order, actions):
        t, b, n = actions.shape
        mask = jnp.ones((t * b, n), bool)

        def f(params):
            return loss_of(MODEL.decode_teacher_forced(params, rep, mask, order, actions.reshape(t * b, n)), actions)
        return jax.value_and_grad(f)(params)

    return value_and_grad


# As the old trainer: -mean of the teacher-forced log-probs, reshaped [T, B, N].
_bc_old = _teacher_forced_bc(lambda dec, actions: -jnp.mean(dec.log_probs.reshape(actions.shape)))
# From the decoder's logits [T, B, N, A] and the labels [T, B, N].
_bc_new = _teacher_forced_bc(lambda dec, actions: bc_loss(dec.logits.reshape(*actions.shape, -1), actions))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bc_from_logits_is_bit_exact_with_teacher_forced_log_probs(seed):
    params, rep, order, actions = teacher_forced_case(seed)
    (l_old, g_old), (l_new, g_new) = _bc_old(params, rep, order, actions), _bc_new(params, rep, order, actions)
    assert abs(float(l_old) - math.log(A)) > 1e-3  # O(1) logits, not a near-uniform policy
    exact(l_new, l_old)
    for a, b in zip(jax.tree.leaves(g_new), jax.tree.leaves(g_old)):
        exact(a, b)


def test_masked_bc_from_logits_equals_masked_teacher_forced_log_probs():
    params, rep, order, actions = teacher_forced_case(5)
    t, b, n = actions.shape
    mask = jnp.asarray(np.random.default_rng(5).random((t * b, n)) < 0.6).at[:, 0].set(True)
    dec = jax.jit(MODEL.decode_teacher_forced)(params, rep, mask, order, actions.reshape(t * b, n))
    want = -jnp.sum(dec.log_probs) / jnp.sum(mask)  # padded slots: log-prob 0, not counted
    got = bc_loss(dec.logits, actions.reshape(t * b, n), mask)
    assert int(jnp.sum(~mask)) > 0
    exact(got, want)  # bit for bit here too (eager, one [T*B, N] batch)


# ------------------------------------------------ 7. per-agent credit and value normalisation
from separ_jax.losses import (  # noqa: E402
    ValueStats,
    denormalize_values,
    normalize_values,
    per_agent_advantage,
    update_value_stats,
    value_moments,
)


def test_per_agent_advantage_normalises_over_every_agent():
    adv = jnp.asarray(np.random.default_rng(0).normal(size=(5, 3, 4)) * 7 + 2, jnp.float32)
    got = np.asarray(per_agent_advantage(adv))
    assert got.shape == (5, 3, 4)
    np.testing.assert_allclose(got.mean(), 0.0, atol=1e-5)
    np.testing.assert_allclose(got.std(), 1.0, atol=1e-4)
    # order preserved per element (an affine map), unlike the joint advantage's mean over agents
    np.testing.assert_allclose(got, (np.asarray(adv) - np.asarray(adv).mean()) / np.asarray(adv).std(), atol=1e-4)


def test_value_stats_debiased_moments_and_round_trip():
    stats = ValueStats.zeros()
    mean, std = value_moments(stats)
    assert float(mean) == 0.0 and float(std) == 1.0  # nothing seen: the identity
    x = jnp.asarray(np.random.default_rng(1).normal(loc=30.0, scale=4.0, size=(200,)), jnp.float32)
    stats = update_value_stats(stats, x)
    mean, std = value_moments(stats)
    # one update of a debiased EMA is exactly the batch's moments
    np.testing.assert_allclose(float(mean), float(jnp.mean(x)), rtol=1e-4)
    np.testing.assert_allclose(float(std), float(jnp.std(x)), rtol=1e-3)
    np.testing.assert_allclose(np.asarray(denormalize_values(normalize_values(x, stats), stats)), np.asarray(x), rtol=1e-5)
    for _ in range(3):  # more batches of the same law keep the estimate
        stats = update_value_stats(stats, x + 1.0)
    mean, _ = value_moments(stats)
    assert 30.0 < float(mean) < 32.0
    tiny = update_value_stats(ValueStats.zeros(), jnp.full((10,), 5.0))
    assert float(value_moments(tiny)[1]) == pytest.approx(0.1)  # variance floor 1e-2


def _reward_modes(individual, alpha=0.5):
    """The env's three reward modes from individual rewards ``[T, B, N]`` (env.rewards)."""
    from env.rewards import shape_rewards
    from env.types import EnvConfig

    out = {}
    for mode in ("individual", "global", "partial"):
        cfg = EnvConfig(num_agents=individual.shape[-1], reward_mode=mode, reward_alpha=alpha)
        out[mode] = jax.vmap(jax.vmap(lambda r: shape_rewards(cfg, r)))(individual)
    return out


def _trainer_for(advantage, value_norm=False):
    from separ_jax.config import resolve_config
    from separ_jax.train import Trainer

    config = resolve_config("smoke", overrides=[f"loss.advantage={advantage}", f"ppo.value_norm={value_norm}"])
    return Trainer(config)  # construction compiles nothing


def test_reward_modes_give_different_policy_gradients_with_per_agent_credit():
    traj, last, rng = random_rollout(5, n_len=4)
    grads = {}
    for advantage in ("per_agent", "joint"):
        trainer = _trainer_for(advantage)
        runner = types.SimpleNamespace(value_stats=None)
        for mode, rewards in _reward_modes(traj.rewards).items():
            t = types.SimpleNamespace(**{**vars(traj), "rewards": rewards})
            adv, _, _ = trainer.advantages(runner, t, last)
            adv = adv[..., None] if adv.ndim == 2 else adv
            g = jax.grad(lambda lp: ppo_loss(lp, traj.log_probs, adv, 0.2)[0])(traj.log_probs)
            grads[advantage, mode] = np.asarray(g)
    modes = ("individual", "global", "partial")
    for i, a in enumerate(modes):
        for b in modes[i + 1:]:
            assert np.abs(grads["per_agent", a] - grads["per_agent", b]).max() > 1e-4, (a, b)
    # The joint advantage cannot tell individual from global credit (the mean of the rewards is
    # the same): the reason per-agent credit exists.
    np.testing.assert_allclose(grads["joint", "individual"], grads["joint", "global"], atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_joint_advantage_in_the_trainer_is_bit_exact_with_the_old_code(seed):
    traj, last, _ = random_rollout(seed)
    trainer = _trainer_for("joint")
    adv, returns, stats = trainer.advantages(types.SimpleNamespace(value_stats=None), traj, last)
    ppo = trainer.config.ppo
    j_old, r_old = _OldTrainer(ppo.gamma, ppo.gae_lambda)._advantages(traj, last)
    exact(adv, j_old)
    exact(returns, r_old)
    assert stats is None


def test_value_norm_targets_are_standardised_and_values_denormalised():
    traj, last, _ = random_rollout(2)
    scaled = types.SimpleNamespace(**{**vars(traj), "rewards": traj.rewards * 50.0 + 20.0})
    trainer = _trainer_for("per_agent", value_norm=True)
    stats0 = update_value_stats(ValueStats.zeros(), jnp.asarray([10.0, 30.0]))
    adv, targets, stats = trainer.advantages(types.SimpleNamespace(value_stats=stats0), scaled, last)
    assert adv.shape == traj.rewards.shape
    # GAE ran in return units on the de-normalised values ...
    values = denormalize_values(scaled.values, stats0)
    finals = denormalize_values(scaled.final_values, stats0)
    _, returns = gae(scaled.rewards, values, denormalize_values(last, stats0), scaled.terminated, scaled.truncated,
                     finals, trainer.config.ppo.gamma, trainer.config.ppo.gae_lambda)
    np.testing.assert_allclose(np.asarray(denormalize_values(targets, stats)), np.asarray(returns), rtol=1e-4, atol=1e-3)
    # ... and the targets are O(1) whatever the reward scale
    assert float(jnp.abs(targets).max()) < 10.0 < float(jnp.abs(returns).max())
