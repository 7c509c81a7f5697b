"""lacam3's swap operation for PIBT: the corridor walks that find swap partners, and the PIBT
search that uses them, jittable and batched over B configurations.

Okumura, "Improving LaCAM for Scalable Eventually Optimal Multi-Agent Pathfinding", IJCAI 2023
(lacam3's ``funcPIBT``): when agent i's best move is onto the cell of agent j and j has to get
past i in a corridor, i tries its candidates in reverse order and pulls j into its own cell.

* :func:`free_neighbours`: the free 4-neighbours of every cell, the graph the walks run on;
* :func:`swap_partners`: each agent's partner (lacam3's ``is_swap_required_and_possible``);
* :func:`swap_search`: ``funcPIBT`` with swap, the next cells of every agent.

Two planners use them: LaCAM's successor generator (:mod:`experts.lacam`, ``swap=True``), with
the agents its constraints fix, and PIBT with swap (:mod:`experts.pibt_swap`), the one-step
planner, with no agent fixed. Both describe an instance as an :class:`experts.lacam.Problem`
(the walks read its ``dist``, ``blocked``, ``goal_ids``, ``goals`` and ``neighbours``) and pass
PIBT's candidate keys and cells (:func:`experts.lacam.candidate_keys`,
:func:`experts.pibt.candidate_keys`). The numpy reference is
:class:`experts.reference.lacam._SwapPIBT`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from env.types import ACTION_DELTAS
from experts import pibt

if TYPE_CHECKING:
    from experts.lacam import Problem


def free_neighbours(obstacles: jax.Array) -> jax.Array:
    """``[H*W, 4]`` int32 flat free 4-neighbours of every cell (LEFT, RIGHT, UP, DOWN), ``NIL``
    where the neighbour is an obstacle or off the map. ``obstacles``: ``[H, W]`` bool."""
    h, w = obstacles.shape
    cells = jnp.arange(h * w, dtype=jnp.int32)
    deltas = jnp.asarray(ACTION_DELTAS[1:])
    rows, cols = cells[:, None] // w + deltas[None, :, 0], cells[:, None] % w + deltas[None, :, 1]
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    flat = jnp.clip(rows, 0, h - 1) * w + jnp.clip(cols, 0, w - 1)
    return jnp.where(inside & ~obstacles.reshape(-1)[flat], flat, pibt.NIL).astype(jnp.int32)


_R, _P = 0, 1  # walker kinds: "swap required" and "swap possible" (lacam3's two corridor walks)


def swap_partners(prob: Problem, cfg: jax.Array, keys: jax.Array, cand: jax.Array, occupant: jax.Array):
    """The static part of lacam3's ``is_swap_required_and_possible`` for every agent of B configurations.

    For agent i with best candidate ``first`` (its first in trial order) standing at ``here``:
      * case a/b: j = the agent on ``first``; it qualifies when ``required(i, j, here, here_j)``
        and ``possible(here_j, here)`` (at call time j must also be unplanned);
      * case c: the first neighbour occupant k (LEFT, RIGHT, UP, DOWN of ``here``, k not on
        ``first``) with ``required(k, i, here, first)`` and ``possible(first, here)``.
    The corridor walks run for all agents at once: 7 walkers per agent (required and possible
    of case a/b, possible of case c, required of case c per neighbour) in one ``while_loop``
    whose every step advances each unfinished walker by one cell.

    Returns:
      ``(ab [B, N] int32 agent or NIL, c [B, N] int32 agent or NIL)``.
    """
    b, n = cfg.shape
    hw = prob.blocked.shape[1]
    nbr = prob.neighbours  # [B, HW, 4]
    gather = jax.vmap(lambda x, i: x[i])  # per-instance gather of x [B, ...] at i [B, ...]
    deg = jnp.sum(nbr >= 0, axis=-1)  # [B, HW]
    goal_of_occupant = gather(prob.goals, jnp.maximum(occupant, 0))
    # A dead end held by an agent standing on its own goal: never a cell to pull into.
    held = (deg == 1) & (occupant != pibt.NIL) & (goal_of_occupant == jnp.arange(hw)[None])
    trial0 = jnp.argmin(keys, axis=-1)  # [B, N] the best candidate's action
    first = jnp.take_along_axis(cand, trial0[..., None], axis=-1)[..., 0]
    moving = first != cfg
    j = gather(occupant, first)
    has_j = moving & (j != pibt.NIL)
    around = gather(nbr, cfg)  # [B, N, 4] cells around here
    k = jnp.where(around >= 0, gather(occupant, jnp.maximum(around, 0)), pibt.NIL)
    has_k = moving[..., None] & (k != pibt.NIL) & (around != first[..., None])
    agent = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (b, n))
    jj = jnp.maximum(j, 0)
    here_j = gather(cfg, jj)
    # Walkers [B, N, 7]: 0 R(i, j, here, here_j), 1 P(here_j, here), 2 P(first, here), 3-6 R(k_u, i, here, first).
    kind = jnp.asarray([_R, _P, _P, _R, _R, _R, _R], jnp.int32)
    rep = lambda x: jnp.broadcast_to(x[..., None], (b, n, 4))
    pusher = jnp.concatenate([agent[..., None], agent[..., None], agent[..., None], jnp.maximum(k, 0)], axis=-1)
    puller = jnp.concatenate([jj[..., None], jj[..., None], jj[..., None], rep(agent)], axis=-1)
    vp = jnp.concatenate([cfg[..., None], here_j[..., None], first[..., None], rep(cfg)], axis=-1)
    vq = jnp.concatenate([here_j[..., None], cfg[..., None], cfg[..., None], rep(first)], axis=-1)
    live = jnp.concatenate([has_j[..., None], has_j[..., None], jnp.any(has_k, -1)[..., None], has_k], axis=-1)
    origin = vp
    pusher_goal = gather(prob.goal_ids, pusher.reshape(b, -1)).reshape(b, n, 7)
    puller_goal = gather(prob.goal_ids, puller.reshape(b, -1)).reshape(b, n, 7)
    dist = lambda goal, cell: gather(prob.dist, (goal * hw + cell).reshape(b, -1)).reshape(b, n, 7)

    def final_required(vp, vq):
        return (dist(puller_goal, vp) < dist(puller_goal, vq)) & (
            (dist(pusher_goal, vp) == 0) | (dist(pusher_goal, vq) < dist(pusher_goal, vp)))

    def cond(c):
        return jnp.any(c[2]) & (c[4] < hw)

    def body(c):
        vp, vq, live, result, steps = c
        # lacam3 counts the cells around vq one could pull into (not vp, not a held dead end).
        around = gather(nbr, vq.reshape(b, -1)).reshape(b, n, 7, 4)
        free = (around >= 0) & (around != vp[..., None])
        free = free & ~gather(held, jnp.maximum(around, 0).reshape(b, -1)).reshape(b, n, 7, 4)
        count = jnp.sum(free, axis=-1)
        slot = jnp.arange(4, dtype=jnp.int32)
        last_free = jnp.max(jnp.where(free, slot, -1), axis=-1)
        tmp = jnp.sum(jnp.where(slot == last_free[..., None], around, 0), axis=-1)
        is_r = kind == _R
        # required: walk while the pusher gets closer; stop (False) at a branch, evaluate at the end.
        closer = dist(pusher_goal, vq) < dist(pusher_goal, vp)
        r_end = ~closer | (count <= 0)
        r_val = jnp.where(closer & (count >= 2), False, final_required(vp, vq))
        # possible: walk until a branch (True), a dead end (False) or back at the origin (False).
        back = vq == origin
        p_end = back | (count >= 2) | (count <= 0)
        p_val = ~back & (count >= 2)
        ends = jnp.where(is_r, r_end | (count >= 2), p_end)
        value = jnp.where(is_r, r_val, p_val)
        stop = live & ends
        result = jnp.where(stop, value, result)
        go = live & ~ends
        return jnp.where(go, vq, vp), jnp.where(go, tmp, vq), go, result, steps + 1

    init = (vp, vq, live, jnp.zeros((b, n, 7), bool), jnp.int32(0))
    _, _, _, result, _ = jax.lax.while_loop(cond, body, init)
    ab = jnp.where(has_j & result[..., 0] & result[..., 1], j, pibt.NIL)
    c_ok = has_k & result[..., 3:] & result[..., 2:3]
    c_first = jnp.min(jnp.where(c_ok, jnp.arange(4), 4), axis=-1)
    c = jnp.where(c_first < 4, jnp.take_along_axis(k, jnp.minimum(c_first, 3)[..., None], axis=-1)[..., 0], pibt.NIL)
    return ab.astype(jnp.int32), c.astype(jnp.int32)


_NONE_TAKEN = -1
_REVERSE = 62  # a reversed key: 62 - key (keys <= 43, so reversed keys stay in 19..62 < INVALID_KEY)


def swap_search(keys: jax.Array, cand: jax.Array, here: jax.Array, occupant: jax.Array, order: jax.Array,
                 fixed: jax.Array, partners) -> jax.Array:
    """lacam3's ``funcPIBT`` with swap, for B configurations: the next cells ``[B, N]`` int32.

    The recursion as a state machine over an explicit stack (one loop step: open a root call,
    or let the agent on top take its next candidate / fail, or return True and pop), exactly the
    recursive reference's order of events:
      * on its first visit an agent picks its swap partner (case a/b's agent if still unplanned,
        else case c's) and, with one, tries its candidates in reverse order;
      * a candidate is skipped when its cell is reserved or its occupant is planned into the
        agent's cell; a taken candidate reserves the cell and calls the unplanned occupant;
      * on returning True, an agent whose taken candidate was its first pulls its unplanned
        partner into its own cell, if that cell is still unreserved;
      * an agent out of candidates stays (reserves its own cell) and its call fails.
    Fixed agents start planned on their cells.
    """
    b, n, _ = keys.shape
    hw = occupant.shape[1]
    ab, cc = partners
    env = jnp.arange(b, dtype=jnp.int32)
    abase, cbase = env * n, env * hw
    drop_n, drop_hw = b * n, b * hw
    keys_f, cand_f = keys.reshape(b * n, 5), cand.reshape(b * n, 5)
    here_f, order_f, occ_f = here.reshape(-1), order.reshape(-1), occupant.reshape(-1)
    ab_f, cc_f = ab.reshape(-1), cc.reshape(-1)
    window = jnp.arange(4, dtype=jnp.int32)
    is_fixed = fixed != pibt.NIL
    nxt0 = jnp.where(is_fixed, fixed, pibt.NIL).reshape(-1)
    reserved0 = jnp.full((b * hw,), pibt.NIL, jnp.int32).at[
        jnp.where(is_fixed, cbase[:, None] + fixed, drop_hw).reshape(-1)].set(
        jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (b, n)).reshape(-1), mode="drop")
    root0 = jnp.where(jnp.all(is_fixed, axis=1), n, 0).astype(jnp.int32)

    def get(x, i):
        return x.at[i].get(mode="promise_in_bounds")

    def cond(c):
        return jnp.any((c["root"] < n) | (c["depth"] > 0))

    def body(c):
        nxt, reserved, last, first_take, partner = c["nxt"], c["reserved"], c["last"], c["first_take"], c["partner"]
        stack, depth, root, ret = c["stack"], c["depth"], c["root"], c["ret"]
        # Open a root call for the first unplanned agent among the next 4 in order.
        no_call = depth == 0
        ahead = root[:, None] + window[None]
        a = get(order_f, abase[:, None] + jnp.minimum(ahead, n - 1))
        unplanned = (ahead < n) & (get(nxt, abase[:, None] + a) == pibt.NIL)
        firstw = jnp.min(jnp.where(unplanned, window[None], 4), axis=1)
        found = firstw < 4
        a = jnp.sum(jnp.where(window[None] == firstw[:, None], a, 0), axis=1)
        start = no_call & found
        root = jnp.minimum(jnp.where(no_call, jnp.where(found, root + firstw + 1, root + 4), root), n)
        depth = jnp.where(start, 1, depth)
        stack = stack.at[jnp.where(start, abase, drop_n)].set(a, mode="drop")
        ret = jnp.where(start, False, ret)
        active = depth > 0
        i = get(stack, abase + jnp.maximum(depth - 1, 0))
        gi = abase + i
        hi = get(here_f, gi)

        # Select: the agent's next candidate (in its possibly reversed order) that is not skipped.
        sel = active & ~ret
        last_i = get(last, gi)
        first_visit = last_i == _NONE_TAKEN
        ab_i = get(ab_f, gi)
        ab_ok = (ab_i != pibt.NIL) & (get(nxt, abase + jnp.maximum(ab_i, 0)) == pibt.NIL)
        partner_i = jnp.where(first_visit, jnp.where(ab_ok, ab_i, get(cc_f, gi)), get(partner, gi))
        k5 = get(keys_f, gi)  # [B, 5]
        v5 = get(cand_f, gi)
        valid = k5 != pibt.INVALID_KEY
        tk = jnp.where(valid, jnp.where((partner_i != pibt.NIL)[:, None], _REVERSE - k5, k5), pibt.INVALID_KEY)
        v5c = jnp.clip(v5, 0, hw - 1)
        res5 = get(reserved, cbase[:, None] + v5c)
        j5 = get(occ_f, cbase[:, None] + v5c)
        back5 = get(nxt, abase[:, None] + jnp.maximum(j5, 0))
        ok = valid & (tk > last_i[:, None]) & (res5 == pibt.NIL) & ~((j5 != pibt.NIL) & (back5 == hi[:, None]))
        best = jnp.min(jnp.where(ok, tk, pibt.INVALID_KEY), axis=1)
        takes = sel & (best < pibt.INVALID_KEY)
        fails = sel & (best == pibt.INVALID_KEY)
        chosen = tk == best[:, None]
        v = jnp.sum(jnp.where(chosen, v5, 0), axis=1)
        j = jnp.where(takes, jnp.sum(jnp.where(chosen, j5, 0), axis=1), pibt.NIL)
        is_first = best == jnp.min(tk, axis=1)
        cell = jnp.where(fails, hi, v)
        reserved = reserved.at[jnp.where(takes | fails, cbase + cell, drop_hw)].set(i, mode="drop")
        nxt = nxt.at[jnp.where(takes | fails, gi, drop_n)].set(cell, mode="drop")
        last = last.at[jnp.where(sel, gi, drop_n)].set(jnp.where(fails, pibt.INVALID_KEY, best), mode="drop")
        first_take = first_take.at[jnp.where(takes, gi, drop_n)].set(is_first, mode="drop")
        partner = partner.at[jnp.where(sel & first_visit, gi, drop_n)].set(partner_i, mode="drop")
        push = takes & (j != pibt.NIL) & (j != i) & (get(nxt, abase + jnp.maximum(j, 0)) == pibt.NIL)
        stack = stack.at[jnp.where(push, abase + jnp.minimum(depth, n - 1), drop_n)].set(j, mode="drop")

        # Return True (a take without push now, or a callee's success earlier): pull, then pop.
        returns = (takes & ~push) | (active & ret)
        s_i = get(partner, gi)
        pull = returns & get(first_take, gi) & (s_i != pibt.NIL)
        pull = pull & (get(nxt, abase + jnp.maximum(s_i, 0)) == pibt.NIL) & (get(reserved, cbase + hi) == pibt.NIL)
        nxt = nxt.at[jnp.where(pull, abase + s_i, drop_n)].set(hi, mode="drop")
        reserved = reserved.at[jnp.where(pull, cbase + hi, drop_hw)].set(s_i, mode="drop")
        depth = jnp.where(push, depth + 1, jnp.where(returns | fails, depth - 1, depth))
        ret = jnp.where(push | fails, False, jnp.where(returns, depth > 0, ret))
        return dict(nxt=nxt, reserved=reserved, last=last, first_take=first_take, partner=partner, stack=stack,
                    depth=depth, root=root, ret=ret)

    carry = dict(
        nxt=nxt0, reserved=reserved0,
        last=jnp.full((b * n,), _NONE_TAKEN, jnp.int32),
        first_take=jnp.zeros((b * n,), bool),
        partner=jnp.full((b * n,), pibt.NIL, jnp.int32),
        stack=jnp.zeros((b * n,), jnp.int32),
        depth=jnp.zeros((b,), jnp.int32), root=root0, ret=jnp.zeros((b,), bool),
    )
    return jax.lax.while_loop(cond, body, carry)["nxt"].reshape(b, n)
