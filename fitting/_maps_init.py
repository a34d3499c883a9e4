"""The per-pixel initialisation of the maps fit by variable projection over a fine shininess grid
(see "initialisation by variable projection" in ``fitting/_maps.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._maps_linalg import cholesky, cholesky_solve, max0, sum0
from ._maps_setup import _Problem
from ._maps_step import _pixel_cost

# ------------------------------------------------------------------------------------------------
# initialisation by variable projection
# ------------------------------------------------------------------------------------------------


def _grid_init(problem: _Problem, tm: Array, tg: Array, grid: Array | None) -> Array:
    """Per-pixel initialisation by variable projection over a fine shininess grid.

    The lighting equation is affine in the material coefficients ``Ke, Ka, Kd, Ks`` (fog
    included), and ``n_s`` enters only through the ``Ks`` term (see docs/API_SPEC.md). So for a
    fixed shininess the best coefficients of every pixel solve a small linear least-squares
    problem exactly, and the columns of that problem cost one render each: the image with one
    free coefficient field set to 1 minus the image with all of them at 0 (a 3-channel field
    gives one column per colour channel, the rows of that colour). The Kd / Ka / Ke columns are
    rendered once; per shininess value only the Ks column (or, with Ks fixed, the base image) is
    rendered again: one render per grid value, no JVP.

    Candidates: the given values as they are, the given values with their coefficients
    re-solved, each value of ``grid`` (applied to every free
    shininess map), and the vertices of the parabolas (in log shininess) through the two lowest
    local minima of the sampled cost and their neighbours. For each, the coefficients are solved
    for, clipped into [0.02, 0.98] (unit) or [0.001, 1] (positive: the usual range; the
    iterations may leave it), and the candidate with the
    lowest per-pixel cost (data + prior, evaluated exactly through the affine model) is kept.
    Channels that are neither coefficients nor shininess keep their initial values.
    """
    kinds = problem.kinds_m()
    lin_leaves = [leaf for leaf in problem.leaves if leaf.is_map and leaf.linear]
    if not lin_leaves:
        return tm
    lin = [c for leaf in lin_leaves for c in range(leaf.offset, leaf.offset + leaf.size)]
    shin = [c for leaf in problem.leaves if leaf.is_map and leaf.kind == "shininess"
            for c in range(leaf.offset, leaf.offset + leaf.size)]
    lin_idx, shin_idx = np.array(lin), np.array(shin, int)
    dt = tm.dtype
    n_rows = problem.targets.shape[0]
    colour = [jnp.asarray((np.arange(n_rows) % 3 == c)[:, None, None], dt) for c in range(3)]
    lo = jnp.array([0.02 if kinds[c] == "unit" else 1e-3 for c in lin], dt)[:, None, None]
    hi = jnp.array([0.98 if kinds[c] == "unit" else 1.0 for c in lin], dt)[:, None, None]
    eye = jnp.eye(len(lin), dtype=dt)[:, :, None, None]
    eps = jnp.finfo(dt).eps
    ks_free = any(leaf.ns_dependent for leaf in lin_leaves)

    def render(values: Array, ns) -> Array:
        th = tm.at[lin_idx].set(values)
        if shin:
            th = th.at[shin_idx].set(jnp.broadcast_to(ns, th[shin_idx].shape))
        return problem.residual(th, tg)

    def columns(leaf_list, ns, base) -> list[Array]:
        cols = []
        for leaf in leaf_list:
            pos = lin.index(leaf.offset)
            values = jnp.zeros((len(lin),) + tm.shape[1:], dt).at[pos:pos + leaf.size].set(1)
            diff = render(values, ns) - base
            cols += [diff] if leaf.size == 1 else [diff * colour[c] for c in range(leaf.size)]
        return cols

    zeros = jnp.zeros((len(lin),) + tm.shape[1:], dt)
    ns0 = tm[shin_idx] if shin else None
    base0 = render(zeros, ns0)
    ind_cols = columns([leaf for leaf in lin_leaves if not leaf.ns_dependent], ns0, base0)

    # channel order of ind_cols + dep_cols, to put the columns back in lin order
    order = [c for leaf in lin_leaves if not leaf.ns_dependent
             for c in range(leaf.offset, leaf.offset + leaf.size)]
    order += [c for leaf in lin_leaves if leaf.ns_dependent
              for c in range(leaf.offset, leaf.offset + leaf.size)]
    order = [lin.index(c) for c in order]

    nl = len(lin)
    dep = [order.index(c) for c in range(nl)]  # position of lin channel c in ind_cols + dep_cols
    n_ind = len(ind_cols)
    # The Gram entries among the shininess-independent columns do not change with ns.
    gram_ind = {(i, j): sum0(ind_cols[i] * ind_cols[j]) for i in range(n_ind)
                for j in range(i, n_ind)}
    rhs_ind = [-sum0(col * base0) for col in ind_cols]

    def candidate(ns):
        """Best clipped coefficients and their exact cost for the shininess map ``ns``."""
        base = base0 if ks_free or not shin else render(zeros, ns)
        cols = ind_cols + columns([leaf for leaf in lin_leaves if leaf.ns_dependent], ns, base)
        entry = {}
        for i in range(len(cols)):
            for j in range(i, len(cols)):
                entry[i, j] = gram_ind[i, j] if j < n_ind else sum0(cols[i] * cols[j])
        rhs = [rhs_ind[i] if (i < n_ind and base is base0) else -sum0(cols[i] * base)
               for i in range(len(cols))]
        a = jnp.stack([jnp.stack([entry[min(dep[c], dep[d]), max(dep[c], dep[d])]
                                  for d in range(nl)]) for c in range(nl)])
        b = jnp.stack([rhs[dep[c]] for c in range(nl)])
        if problem.has_prior:
            wp = problem.prior_wm[lin_idx][:, None, None]
            a = a + eye * wp
            b = b + wp * problem.prior_m[lin_idx]
        diag = jnp.stack([a[i, i] for i in range(nl)])
        ridge = eps * jnp.maximum(max0(diag), 1.0)
        values = cholesky_solve(cholesky(a + eye * ridge[None, None]), b)
        values = jnp.clip(values, lo, hi)
        th = tm.at[lin_idx].set(values)
        if shin:
            th = th.at[shin_idx].set(jnp.broadcast_to(ns, th[shin_idx].shape))
        r = base
        for c in range(nl):  # exact: the image is affine in the coefficients
            r = r + cols[dep[c]] * values[c]
        return th, _pixel_cost(problem, r, th)

    if not shin or grid is None or grid.shape[0] < 3:
        return candidate(ns0)[0]
    n = grid.shape[0]
    x = jnp.broadcast_to(jnp.log(grid)[:, None, None], (n,) + tm.shape[1:])

    def vertex(costs, rank):
        """Vertex (log ns) of the parabola through the rank-th lowest local minimum of the
        sampled cost and its neighbours. A narrow true valley can sit between two grid values
        with a higher sampled cost than a broad spurious minimum; its vertex does not."""
        inf = jnp.asarray(jnp.inf, costs.dtype)
        left = jnp.concatenate([jnp.full_like(costs[:1], inf), costs[:-1]])
        right = jnp.concatenate([costs[1:], jnp.full_like(costs[:1], inf)])
        ranked = jnp.argsort(jnp.where((costs <= left) & (costs <= right), costs, inf), axis=0)
        i = jnp.clip(jnp.take(ranked, rank, axis=0), 1, n - 2)  # a minimum at an end: neighbours
        pick = lambda a, j: jnp.take_along_axis(a, j[None], axis=0)[0]  # noqa: E731
        (x0, x1, x2), (c0, c1, c2) = ([pick(a, i + d) for d in (-1, 0, 1)] for a in (x, costs))
        num = (x1 - x0) ** 2 * (c1 - c2) - (x1 - x2) ** 2 * (c1 - c0)
        den = (x1 - x0) * (c1 - c2) - (x1 - x2) * (c1 - c0)
        ok = (den != 0) & jnp.isfinite(num) & jnp.isfinite(den)
        return jnp.where(ok, jnp.clip(x1 - 0.5 * num / jnp.where(ok, den, 1), x0, x2), x1)

    # One scan over n grid values, then the 2 refined vertices, then the given values: the
    # candidate is traced once (compile time).
    def body(carry, i):
        best, best_cost, costs = carry
        shape = ns0.shape  # (number of shininess channels, H, W)
        ns = jax.lax.cond(
            i < n,
            lambda: jnp.broadcast_to(grid[jnp.minimum(i, n - 1)], shape),
            lambda: jax.lax.cond(i < n + 2,
                                 lambda: jnp.broadcast_to(jnp.exp(vertex(costs, i - n)), shape),
                                 lambda: ns0))
        th, cost = candidate(ns)
        slot = jnp.minimum(i, n - 1)
        costs = jax.lax.dynamic_update_index_in_dim(
            costs, jnp.where(i < n, cost, costs[slot]), slot, 0)
        # A candidate must beat the incumbent by more than rounding: a pixel no light reaches
        # has the same cost for every candidate (its columns are 0), and a 1-ulp difference
        # between two compiled renders must not replace its given values (measured: the cost
        # of the given values 1e-40 against an exact 0, which moved kd from 0.5 to 0.02).
        better = cost < best_cost - margin
        best = jnp.where(better[None], th, best)
        return (best, jnp.where(better, cost, best_cost), costs), None

    given_cost = _pixel_cost(problem, problem.residual(tm, tg), tm)  # the start itself
    margin = 16 * eps * (given_cost + eps * problem.target_energy)
    init = (tm, given_cost, jnp.full((n,) + tm.shape[1:], jnp.inf, dt))
    (best, _, _), _ = jax.lax.scan(body, init, jnp.arange(n + 3))
    return best
