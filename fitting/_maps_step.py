"""The per-pixel Levenberg-Marquardt iteration of the maps fit (see "The solver" in
``fitting/_maps.py``): the solver state and options, the per-pixel and total costs, the damped
Gauss-Newton step with Marquardt scaling and the fraction-to-the-boundary rule
(``_solve_step``: exact per-pixel block solves, or the smoothness-coupled solve), Nielsen's
damping update, one iteration with per-pixel (or, coupled, whole-problem) acceptance and
termination (``_iterate``), and the loop (``_run_maps``). The globals' outer loop is in
``_maps_lights``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._maps_jacobian import _global_apply, _global_blocks, _linearize
from ._maps_linalg import (
    arrow_apply,
    arrow_factor,
    block_dot,
    block_gram,
    block_tdot,
    extreme_eigenvalues,
    max0,
    min0,
    sum0,
)
from ._maps_setup import _Problem
from ._maps_smooth import (
    _degree,
    _diff,
    _diff_t,
    _edge_masks,
    _smooth_cost,
    _smooth_cost_and_weights,
    _smooth_solve,
)

# ------------------------------------------------------------------------------------------------
# steps that stay strictly inside the bounds
# ------------------------------------------------------------------------------------------------


def _limit_step(theta: Array, step: Array, lo: Array, hi: Array) -> Array:
    """Fraction-to-the-boundary rule: scale the step of each pixel (leading axis = channels) by
    one factor in (0, 1], so that no coordinate moves more than 90% of the way to its bound. The
    iterates stay strictly feasible and each pixel's step keeps its direction (so its predicted
    decrease stays positive). ``lo``/``hi`` broadcast against ``theta``."""
    room = jnp.where(step > 0, hi - theta, theta - lo)  # distance to the bound ahead
    need = jnp.abs(step)
    ratio = jnp.where(need > _TO_BOUNDARY * room,
                      _TO_BOUNDARY * room / jnp.where(need > 0, need, 1), 1)
    return step * min0(ratio)[None] if step.ndim > 1 else step * jnp.min(ratio, initial=1.0)


_TO_BOUNDARY = 0.9


# ------------------------------------------------------------------------------------------------
# one Levenberg-Marquardt iteration
# ------------------------------------------------------------------------------------------------


class _State(NamedTuple):
    tm: Array  # (K, H, W) accepted maps, physical values, strictly inside their bounds
    tg: Array  # (G,) accepted globals
    r: Array  # (R, H, W) residuals at (tm, tg)
    jm: Array  # (K, R, H, W) d r / d theta_m at (tm, tg)
    jp: Array | None  # (Q, R, H, W) global probes
    cost: Array  # (H, W) per-pixel data + prior cost
    cost_total: Array  # () F
    lam: Array  # (H, W) damping (equal everywhere for coupled problems)
    nu: Array  # (H, W)
    tm_c: Array  # the proposed candidate, evaluated at the top of the next iteration
    tg_c: Array
    pred_p: Array  # (H, W) predicted decrease of the per-pixel cost for the candidate
    pred: Array  # () predicted decrease of F
    done: Array  # (H, W) bool: pixel converged (or not in the mask)
    counts: Array  # (H, W) bool: pixel must converge for the solve to stop (see _iterate)
    stalled: Array  # (H, W) bool: stopped by the damping cap while its step was not small
    failed: Array  # () bool: the linear solve of the coupled step failed (see _solve_step)
    finished: Array  # () bool
    step: Array  # () int: evaluations so far (the first is the initial point)


class _Options(NamedTuple):
    """Numbers are arrays (no recompilation when they change); ``cg_max_steps`` is static."""

    rtol: Array
    atol: Array
    max_steps: Array
    cg_max_steps: int
    cg_rtol: Array
    lam0: Array
    grid: Array | None  # shininess values tried by the initialisation
    constrained_tol: Array
    inner_steps: Array  # joint fit: maps iterations per global step


_LAM_MIN, _LAM_MAX = 1e-12, 1e12


def _pixel_cost(problem: _Problem, r: Array, theta: Array) -> Array:
    cost = sum0(r**2)
    if problem.has_prior:
        cost = cost + sum0(problem.prior_wm[:, None, None] * (theta - problem.prior_m) ** 2)
    return cost


def _global_prior_cost(problem: _Problem, theta_g: Array) -> Array:
    if not problem.has_prior or problem.n_globals == 0:
        return jnp.zeros((), theta_g.dtype)
    return jnp.sum(problem.prior_wg * (theta_g - problem.prior_g) ** 2)


def _total_cost(problem: _Problem, cost_p: Array, theta_m: Array, theta_g: Array) -> Array:
    return (jnp.sum(jnp.where(problem.valid, cost_p, 0)) + _smooth_cost(problem, theta_m)
            + _global_prior_cost(problem, theta_g))


def _init_state(problem: _Problem, tm: Array, tg: Array, opts: _Options,
                lam: Array | None = None) -> _State:
    """The state before the first evaluation: the initial point is the pending candidate."""
    k, r_rows = problem.n_channels, problem.targets.shape[0]
    shape, dt = tm.shape[1:], tm.dtype
    q = len(problem.probes)
    inf = jnp.full(shape, jnp.inf, dt)
    return _State(
        tm=tm, tg=tg, r=jnp.zeros((r_rows,) + shape, dt), jm=jnp.zeros((k, r_rows) + shape, dt),
        jp=jnp.zeros((q, r_rows) + shape, dt) if problem.n_globals else None,
        cost=inf, cost_total=jnp.asarray(jnp.inf, dt),
        lam=jnp.full(shape, opts.lam0, dt) if lam is None else lam, nu=jnp.full(shape, 2.0, dt),
        tm_c=tm, tg_c=tg, pred_p=inf, pred=jnp.asarray(jnp.inf, dt),
        done=~problem.valid, counts=problem.valid, stalled=jnp.zeros(shape, bool),
        failed=jnp.array(False), finished=jnp.array(False), step=jnp.array(0),
    )


def _data_blocks(problem: _Problem, st) -> tuple[Array, Array, Array]:
    """Per-pixel ``A_p = J_p^T J_p`` (K, K, H, W), gradient ``J_p^T r_p`` (K, H, W) and the
    separable diagonal the prior adds (K, H, W), with the prior's gradient included."""
    a = block_gram(st.jm, st.jm)
    grad = block_tdot(st.jm, st.r)
    diag_extra = jnp.zeros_like(grad)  # separable part added to the blocks' diagonal (prior)
    if problem.has_prior:
        wp = problem.prior_wm[:, None, None]
        diag_extra = diag_extra + wp
        grad = grad + wp * (st.tm - problem.prior_m)
    return a, grad, diag_extra


def _marquardt_scale(problem: _Problem, d_scale: Array) -> Array:
    """``D^-1/2`` of the Marquardt scaling ``D = d_scale`` (K, H, W), each channel's entries
    floored at ``eps`` times that channel's largest one in the mask."""
    dt = d_scale.dtype
    tau = jnp.finfo(dt).eps * jnp.maximum(
        jnp.max(jnp.where(problem.valid, d_scale, 0), axis=(1, 2)), jnp.finfo(dt).tiny)
    return jax.lax.rsqrt(jnp.maximum(d_scale, tau[:, None, None]))


def _solve_step(problem: _Problem, st: _State, opts: _Options, lam_g: Array | None = None):
    """The damped Gauss-Newton step (dm (K, H, W), dg (G,)) and its predicted cost decrease.

    Returns ``(dm, dg, pred_p (H, W), pred (), gram (K, K, H, W), solve_failed ())``;
    ``solve_failed`` (coupled problems only) says that the step is not finite or that the CG
    solve broke down before its first step, so that the step carries no information.

    Normal equations ``(M + lam D) d = -grad`` with Marquardt scaling ``D = diag(M)``, solved in
    the scaled variables ``x = D^(1/2) d``: ``(D^-1/2 M D^-1/2 + lam I) x = -D^-1/2 grad``. The
    step is then cut by the fraction-to-the-boundary rule and the predicted decrease is that of
    the cut step. ``lam_g`` is the damping of the global block (globals only).
    """
    k, g = problem.n_channels, problem.n_globals
    dt = st.tm.dtype
    eps = jnp.finfo(dt).eps
    theta = st.tm
    a, grad, diag_extra = _data_blocks(problem, st)
    smooth = problem.smooth_kind is not None
    if smooth:
        _, (ox, oy) = _smooth_cost_and_weights(problem, theta)
        dx, dy = _diff(theta)
        grad = grad + _diff_t(ox * dx, oy * dy)
        diag_smooth = _degree(ox, oy)
    else:
        diag_smooth = jnp.zeros_like(grad)
    diag_a = jnp.stack([a[i, i] for i in range(k)]) + diag_extra
    s = _marquardt_scale(problem, diag_a + diag_smooth)
    eye = jnp.eye(k, dtype=dt)[:, :, None, None]
    a_hat = (s[:, None] * s[None, :]) * a + eye * (diag_extra * s**2 + st.lam)[None]
    rhs_m = -s * grad

    if g:
        blocks = _global_blocks(problem, st.jm, st.jp, st.r)
        bmat, grad_g = blocks.b, blocks.grad
        if problem.has_prior:
            bmat = bmat + jnp.diag(problem.prior_wg)
            grad_g = grad_g + problem.prior_wg * (st.tg - problem.prior_g)
        dg_scale = jnp.diagonal(bmat)
        tau_g = eps * jnp.maximum(jnp.max(dg_scale), jnp.finfo(dt).tiny)
        s_g = jax.lax.rsqrt(jnp.maximum(dg_scale, tau_g))
        c_hat = s[:, None] * blocks.c * s_g[None, :, None, None]
        b_hat = s_g[:, None] * bmat * s_g[None, :] + lam_g * jnp.eye(g, dtype=dt)
        rhs_g = -s_g * grad_g
    else:
        c_hat = b_hat = rhs_g = None

    # The block-arrow part (blocks + smoothness diagonal): the exact solver without smoothness,
    # the (block-Jacobi + Schur) preconditioner with it.
    arrow = arrow_factor(a_hat + eye * (diag_smooth * s**2)[None], c_hat, b_hat)
    if not smooth:
        xm, xg = arrow_apply(arrow, rhs_m, rhs_g)
        solve_failed = jnp.array(False)  # per pixel: a non-finite step is rejected per pixel
    else:
        xm, xg, solve_failed = _smooth_solve(a_hat, s, (ox, oy), arrow, c_hat, b_hat, rhs_m,
                                             rhs_g, opts.cg_rtol, opts.cg_max_steps)

    lo, hi = problem.bounds_m(dt)
    dm = _limit_step(theta, s * xm, lo, hi)
    if problem.separable:
        dm = jnp.where(st.done[None], 0, dm)
    if g:
        lo_g, hi_g = problem.bounds_g(dt)
        dg = _limit_step(st.tg, s_g * xg, lo_g, hi_g)
    else:
        dg = jnp.zeros((0,), dt)

    # Predicted decrease of the model of F, per pixel (data + prior) and in total.
    jd = block_dot(st.jm, dm)
    if g:
        jd = jd + _global_apply(problem, st.jp, dg)
    pred_p = -sum0((2 * st.r + jd) * jd)
    if problem.has_prior:
        pred_p = pred_p - sum0(problem.prior_wm[:, None, None]
                               * (2 * (theta - problem.prior_m) + dm) * dm)
    pred_p = jnp.where(problem.valid, pred_p, 0)
    pred = jnp.sum(pred_p)
    if smooth:
        ex, ey = _diff(dm)
        pred = pred - jnp.sum(ox * (2 * dx + ex) * ex) - jnp.sum(oy * (2 * dy + ey) * ey)
    if g and problem.has_prior:
        pred = pred - jnp.sum(problem.prior_wg * (2 * (st.tg - problem.prior_g) + dg) * dg)
    solve_failed = solve_failed | ~jnp.all(jnp.isfinite(dm)) | ~jnp.all(jnp.isfinite(dg))
    if problem.separable:
        solve_failed = jnp.array(False)
    return dm, dg, pred_p, pred, a, solve_failed


def _nielsen(lam, nu, accept, rho):
    """Nielsen's damping update: shrink by max(1/3, 1 - (2 rho - 1)^3) on success, else grow."""
    shrink = jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3)
    lam = jnp.where(accept, lam * shrink, lam * nu)
    nu = jnp.where(accept, 2.0, 2 * nu)
    lam_min = jnp.maximum(_LAM_MIN, 10 * jnp.finfo(lam.dtype).eps)
    return jnp.clip(lam, lam_min, _LAM_MAX), jnp.minimum(nu, 2.0**30)


def _iterate(problem: _Problem, st: _State, opts: _Options) -> _State:
    """One iteration of the maps solver (no globals; see ``_maps_lights._outer_iterate`` for those).

    Evaluate the pending candidate (residuals and Jacobian, in one linearisation), accept or
    reject it (per pixel when the pixels are independent, as a whole when smoothness couples
    them), update the damping, and propose the next step. The first call evaluates the initial
    point and accepts it."""
    first = st.step == 0
    r_c, jm_c, _ = _linearize(problem, st.tm_c, st.tg_c)
    cost_c = _pixel_cost(problem, r_c, st.tm_c)

    if problem.separable:
        actual = st.cost - cost_c
        ok = st.pred_p > 0
        rho = jnp.where(ok, actual / jnp.where(ok, st.pred_p, 1), 0)
        accept = first | (ok & (rho > 0) & ~st.done)
        lam, nu = _nielsen(st.lam, st.nu, accept, rho)
        keep = first | st.done
        lam, nu = jnp.where(keep, st.lam, lam), jnp.where(keep, st.nu, nu)
        tm = jnp.where(accept[None], st.tm_c, st.tm)
        r = jnp.where(accept[None], r_c, st.r)
        jm = jnp.where(accept[None, None], jm_c, st.jm)
        cost = jnp.where(accept, cost_c, st.cost)
        cost_total = jnp.sum(jnp.where(problem.valid, cost, 0))
    else:
        total_c = _total_cost(problem, cost_c, st.tm_c, st.tg_c)
        actual = st.cost_total - total_c
        ok = st.pred > 0
        rho = jnp.where(ok, actual / jnp.where(ok, st.pred, 1), 0)
        accept = first | (ok & (rho > 0) & jnp.isfinite(total_c))
        lam, nu = _nielsen(st.lam, st.nu, accept, rho)
        lam, nu = jnp.where(first, st.lam, lam), jnp.where(first, st.nu, nu)
        sel = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        tm, r, jm = sel(st.tm_c, st.tm), sel(r_c, st.r), sel(jm_c, st.jm)
        cost = sel(cost_c, st.cost)
        cost_total = sel(total_c, st.cost_total)
    st = st._replace(tm=tm, r=r, jm=jm, cost=cost, cost_total=cost_total, lam=lam, nu=nu)

    dm, _, pred_p, pred, gram, solve_failed = _solve_step(problem, st, opts)
    # Converged: the proposed step is small in every channel (Cauchy-style, as optimistix), or
    # nothing is left that float arithmetic can resolve (predicted decrease below 4 eps of the
    # cost).
    eps = jnp.finfo(tm.dtype).eps
    small = ((max0(jnp.abs(dm) - opts.rtol * jnp.abs(tm)) <= opts.atol)
             | ((pred_p >= 0) & (pred_p <= 4 * eps * cost)) | ~problem.valid)
    # Which pixels must converge before the solve stops: those that are well posed now, i.e.
    # sigma_min of J_rel (with the prior's and, diagonally, the smoothness's contributions)
    # >= constrained_tol. An unconstrained pixel can crawl for ever along its flat valley.
    scale = jnp.maximum(jnp.abs(tm), 1e-2)
    reg = jnp.zeros_like(tm)
    if problem.has_prior:
        reg = reg + problem.prior_wm[:, None, None]
    if problem.smooth_kind is not None:
        vx, vy = _edge_masks(problem.valid)
        reg = reg + problem.smooth_w[:, None, None] * _degree(vx.astype(tm.dtype),
                                                             vy.astype(tm.dtype))[None]
    eye = jnp.eye(problem.n_channels, dtype=tm.dtype)[:, :, None, None]
    well_posed = gram * scale[:, None] * scale[None, :] + eye * (reg * scale**2)[None]
    ev_min, _ = extreme_eigenvalues(well_posed, iters=8)
    counts = problem.valid & (ev_min >= opts.constrained_tol**2)
    # A pixel (or, coupled, the whole problem) whose damping reached its cap without a small
    # step has *stalled*: no step was accepted however short, e.g. because every step was
    # non-finite. That ends its iterations, but it has not converged (MapsRESULTS.stalled).
    if problem.separable:
        # Done pixels are frozen (their next steps are 0); unconstrained pixels keep iterating
        # while the loop runs, but do not hold it up.
        capped = ~st.done & (lam >= _LAM_MAX) & ~small
        done = st.done | small | capped
        stalled = st.stalled | capped
        failed = st.failed
        finished = jnp.all(done | ~counts)
    else:
        no_gain = (pred >= 0) & (pred <= 4 * eps * cost_total)
        converged = jnp.all(small | ~counts) | no_gain
        capped = (lam.reshape(-1)[0] >= _LAM_MAX) & ~converged
        done = small | no_gain
        stalled = capped & ~small
        failed = solve_failed  # stop at once: more damping does not mend a non-finite solve
        finished = converged | capped | failed
    return st._replace(tm_c=tm + dm, pred_p=pred_p, pred=pred, done=done, counts=counts,
                       stalled=stalled, failed=failed, finished=finished, step=st.step + 1)


def _run_maps(problem: _Problem, tm0: Array, lam0: Array | None, max_steps: Array,
              opts: _Options) -> _State:
    """The maps solver (no globals) from ``tm0``, for at most ``max_steps`` steps."""
    st = _init_state(problem, tm0, jnp.zeros((0,), tm0.dtype), opts, lam0)
    return jax.lax.while_loop(lambda s: (s.step <= max_steps) & ~s.finished,
                              lambda s: _iterate(problem, s, opts), st)
