"""The globals of the maps fit (light positions and other non-map fields; see "globals by variable
projection" in ``fitting/_maps.py``): their Gauss-Newton step on the reduced (Schur-complement)
system of the projected global columns, and the outer Levenberg-Marquardt iteration that
alternates it with per-pixel map solves.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._maps_init import _grid_init
from ._maps_jacobian import _global_apply, _global_blocks, _global_probes_at
from ._maps_linalg import block_dot, cholesky, cholesky_solve, sum0
from ._maps_setup import _Problem
from ._maps_step import (
    _LAM_MAX,
    _data_blocks,
    _global_prior_cost,
    _limit_step,
    _marquardt_scale,
    _nielsen,
    _Options,
    _run_maps,
    _solve_step,
    _State,
)

# ------------------------------------------------------------------------------------------------
# the globals: variable projection around the per-pixel solves
# ------------------------------------------------------------------------------------------------


def _reduced_step(problem: _Problem, st: _State, w: Array, lam_g: Array, opts: _Options):
    """The joint Gauss-Newton step of the globals by variable projection, for block-diagonal
    maps (no smoothness): returns (dm, dg, pred) like :func:`_solve_step`.

    The reduced (Schur) system ``S dg = -g_red`` is formed from the *projected* global columns
    ``E_p = J_g,p - J_m,p A_p^-1 C_p`` (each pixel's part of the global columns that its own
    parameters cannot explain): ``S = sum_p E_p^T E_p`` and ``g_red = sum_p E_p^T r~_p`` with
    ``r~_p = r_p - J_m,p A_p^-1 J_m,p^T r_p``. Algebraically this is ``B - C^T A^-1 C``, but the
    subtraction of two large sums loses the small difference in float32 (the light positions
    then converge linearly, by a factor of about 2 per step, measured at 128 x 128); the
    projected form has only per-pixel cancellation, like QR against the normal equations.
    ``w`` selects the pixels that drive the globals; ``A_p`` carries a tiny damping
    ``10 sqrt(eps)`` (Marquardt-scaled) so that rank-deficient pixels stay solvable.
    """
    k, g = problem.n_channels, problem.n_globals
    dt = st.tm.dtype
    eps = jnp.finfo(dt).eps
    theta = st.tm
    a, grad, diag_extra = _data_blocks(problem, st)
    s = _marquardt_scale(problem, jnp.stack([a[i, i] for i in range(k)]) + diag_extra)
    eye = jnp.eye(k, dtype=dt)[:, :, None, None]
    lam_p = 10 * jnp.sqrt(eps)
    factor = cholesky((s[:, None] * s[None, :]) * a + eye * (diag_extra * s**2 + lam_p)[None])
    blocks = _global_blocks(problem, st.jm, st.jp, st.r)
    ainv_c = s[:, None] * cholesky_solve(factor, s[:, None] * blocks.c)  # (K, G, H, W)
    ainv_g = s * cholesky_solve(factor, s * grad)  # (K, H, W)
    mask = np.array(problem.row_mask, bool)
    wf = w.astype(dt)
    cols = []
    for j, q in enumerate(problem.probe_of):
        e = jnp.where(jnp.asarray(mask[j])[:, None, None], st.jp[q], 0) - block_dot(
            st.jm, ainv_c[:, j])
        cols.append(e * wf)
    e = jnp.stack(cols)  # (G, R, H, W): projected global columns
    r_proj = (st.r - block_dot(st.jm, ainv_g)) * wf
    e2 = e.reshape(g, -1)
    smat = e2 @ e2.T
    g_red = e2 @ r_proj.reshape(-1)
    if problem.has_prior:
        smat = smat + jnp.diag(problem.prior_wg)
        g_red = g_red + problem.prior_wg * (st.tg - problem.prior_g)
    dg_scale = jnp.maximum(jnp.diagonal(smat), eps * jnp.maximum(jnp.max(jnp.diagonal(smat)),
                                                                   jnp.finfo(dt).tiny))
    s_g = jax.lax.rsqrt(dg_scale)
    m_hat = s_g[:, None] * smat * s_g[None, :] + lam_g * jnp.eye(g, dtype=dt)
    dg = -s_g * jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(m_hat), True), s_g * g_red)
    lo_g, hi_g = problem.bounds_g(dt)
    dg = _limit_step(st.tg, dg, lo_g, hi_g)
    dm = -(ainv_g + jnp.tensordot(dg, ainv_c, axes=((0,), (1,))))  # the maps' response
    lo, hi = problem.bounds_m(dt)
    dm = _limit_step(theta, dm, lo, hi)
    jd = block_dot(st.jm, dm) + _global_apply(problem, st.jp, dg)
    pred_p = -sum0((2 * st.r + jd) * jd)
    if problem.has_prior:
        pred_p = pred_p - sum0(problem.prior_wm[:, None, None]
                               * (2 * (theta - problem.prior_m) + dm) * dm)
    pred = jnp.sum(jnp.where(w, pred_p, 0))
    if problem.has_prior:
        pred = pred - jnp.sum(problem.prior_wg * (2 * (st.tg - problem.prior_g) + dg) * dg)
    return dm, dg, pred


class _Outer(NamedTuple):
    """State of the joint fit: the globals' Levenberg-Marquardt around inner map solves."""

    inner: _State  # the accepted inner solve (maps at the accepted globals)
    tg: Array  # (G,) accepted globals
    jp: Array  # (Q, R, H, W) global probes at the accepted point
    lam_g: Array
    nu_g: Array
    polish: Array  # () bool: the globals have converged; one last maps solve to follow
    stalled: Array  # () bool: the globals' damping reached its cap without a small step
    failed: Array  # () bool: a step of the globals was not finite
    finished: Array
    step: Array  # outer steps so far (the first is the initial inner solve)
    inner_steps: Array  # inner iterations, summed


def _outer_iterate(problem: _Problem, ost: _Outer, opts: _Options) -> _Outer:
    """One step of the joint fit (variable projection with a Schur-complement step).

    The joint damped Gauss-Newton step (maps and globals, Schur complement) proposes new globals
    and, through the maps' coupling blocks, a warm start for the maps; then the maps are solved
    for again at the new globals (the per-pixel solver, at most ``inner_steps`` iterations, after
    the per-pixel global search of :func:`_grid_init` when the globals moved by more than 0.1%),
    and the globals are accepted if the cost F after that inner solve is lower. Each pixel keeps
    its own damping; the globals have their own. The first call runs the inner solve at the
    initial globals; once the globals have converged, a last call polishes the maps (up to
    ``max_steps`` iterations) at the final globals.
    """
    first, polish = ost.step == 0, ost.polish
    inner = ost.inner
    # The maps' blocks in the Schur complement model their response to the globals (variable
    # projection); they get a small fixed damping, not the inner solve's (which may be large
    # where a pixel stalled), so that the reduced model is the Gauss-Newton one.
    lam_p = jnp.full_like(inner.lam, 10 * jnp.sqrt(jnp.finfo(inner.lam.dtype).eps))
    # The globals are driven by the pixels the data constrain (inner.counts; all pixels when
    # smoothness or a prior is on): a pixel with a flat valley absorbs any change of the
    # globals along it and only adds noise to the comparison of reduced costs.
    w = inner.counts
    if problem.smooth_kind is None:
        view = inner._replace(tg=ost.tg, jp=ost.jp)
        dm, dg, pred = _reduced_step(problem, view, w, ost.lam_g, opts)
        bad = jnp.array(False)
    else:  # coupled maps: the arrow system with CG (see _solve_step)
        view = inner._replace(tg=ost.tg, jp=ost.jp * w[None, None], lam=lam_p,
                              done=jnp.zeros_like(inner.done))
        dm, dg, pred_p, pred, _, bad = _solve_step(problem, view, opts, lam_g=ost.lam_g)
        pred = pred - jnp.sum(jnp.where(problem.valid & ~w, pred_p, 0))
    still = first | polish
    bad = ~still & (bad | ~jnp.all(jnp.isfinite(dg)))
    dm, dg = jnp.where(still, 0, dm), jnp.where(still, 0, dg)
    tg_c = ost.tg + dg
    n_inner = jnp.where(polish, opts.max_steps, opts.inner_steps)
    frozen = problem.freeze_globals(tg_c)
    start = inner.tm + dm
    if opts.grid is not None:
        # The per-pixel problems are multimodal (specular lobes): at new globals a pixel's best
        # basin can change, and a warm start alone keeps it in the old one. So a step that
        # moves the globals re-runs the per-pixel global search (its candidates include the
        # warm start).
        moved = jnp.max(jnp.abs(dg) / (jnp.abs(ost.tg) + 1), initial=0.0) > 1e-3
        start = jax.lax.cond(
            first | moved | polish,
            lambda: jnp.where(problem.valid[None],
                              _grid_init(frozen, start, tg_c[:0], opts.grid), start),
            lambda: start)
    cand = _run_maps(frozen, start, None, n_inner, opts)  # fresh damping: no stale lam_p

    def reduced(st):  # F over the driving pixels
        if problem.smooth_kind is not None:
            return st.cost_total
        return jnp.sum(jnp.where(w, st.cost, 0))

    total_c = reduced(cand) + _global_prior_cost(problem, tg_c)
    total = reduced(inner) + _global_prior_cost(problem, ost.tg)
    ok = pred > 0
    rho = jnp.where(ok, (total - total_c) / jnp.where(ok, pred, 1), 0)
    accept = still | (ok & (total_c < total) & jnp.isfinite(total_c))
    lam_g, nu_g = _nielsen(ost.lam_g, ost.nu_g, accept, rho)
    lam_g, nu_g = jnp.where(still, ost.lam_g, lam_g), jnp.where(still, ost.nu_g, nu_g)
    inner = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), cand, inner)
    tg = jnp.where(accept, tg_c, ost.tg)
    jp = jax.lax.cond(accept & ~polish, lambda: _global_probes_at(problem, cand.tm, tg_c),
                      lambda: ost.jp)
    # The globals' Gauss-Newton steps converge quadratically, so their tolerance is tighter
    # than the maps' (each costs one more inner solve, and every pixel depends on them).
    small_g = jnp.max(jnp.abs(dg) - 1e-2 * opts.rtol * jnp.abs(ost.tg),
                      initial=0.0) <= 1e-2 * opts.atol
    eps = jnp.finfo(tg.dtype).eps
    settled = small_g | ((pred >= 0) & (pred <= 4 * eps * total))
    stalled = ~first & ~settled & (lam_g >= _LAM_MAX)  # see _iterate; not converged
    converged_g = ~first & (settled | stalled | bad)
    return _Outer(inner=inner, tg=tg, jp=jp, lam_g=lam_g, nu_g=nu_g,
                  polish=~polish & converged_g, stalled=jnp.where(polish, ost.stalled, stalled),
                  failed=ost.failed | bad, finished=polish, step=ost.step + 1,
                  inner_steps=ost.inner_steps + cand.step - 1)
