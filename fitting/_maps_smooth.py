"""The smoothness term of the maps fit (L2 or Charbonnier TV between valid 4-neighbours; see the
cost in ``fitting/_maps.py``): forward differences and their adjoint, edge weights and the
quadratic model of TV (iteratively reweighted least squares), and the smoothness-coupled solve
of a damped step: matrix-free ``D^T Omega D`` plus the pixel blocks (and the globals), by PCG
preconditioned with the exact block-arrow inverse (block-Jacobi).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from ._maps_linalg import arrow_apply, pcg, spd_matvec
from ._maps_setup import _Problem

# ------------------------------------------------------------------------------------------------
# smoothness: forward differences between valid 4-neighbours
# ------------------------------------------------------------------------------------------------


def _diff(v: Array) -> tuple[Array, Array]:
    return v[..., :, 1:] - v[..., :, :-1], v[..., 1:, :] - v[..., :-1, :]


def _pads(x: Array):
    nb = x.ndim - 2
    padw = lambda lo, hi: [(0, 0)] * nb + [(0, 0), (lo, hi)]  # noqa: E731
    padh = lambda lo, hi: [(0, 0)] * nb + [(lo, hi), (0, 0)]  # noqa: E731
    return padw, padh


def _diff_t(ex: Array, ey: Array) -> Array:
    """Adjoint of :func:`_diff`."""
    padw, padh = _pads(ex)
    return (jnp.pad(ex, padw(1, 0)) - jnp.pad(ex, padw(0, 1))
            + jnp.pad(ey, padh(1, 0)) - jnp.pad(ey, padh(0, 1)))


def _degree(ox: Array, oy: Array) -> Array:
    """Sum of the weights of the edges at each pixel (the diagonal of D^T Omega D)."""
    padw, padh = _pads(ox)
    return (jnp.pad(ox, padw(1, 0)) + jnp.pad(ox, padw(0, 1))
            + jnp.pad(oy, padh(1, 0)) + jnp.pad(oy, padh(0, 1)))


def _edge_masks(valid: Array) -> tuple[Array, Array]:
    return valid[:, 1:] & valid[:, :-1], valid[1:, :] & valid[:-1, :]


def _smooth_cost_and_weights(problem: _Problem, theta: Array):
    """(cost S(theta) (scalar), edge weights (omega_x, omega_y) of the quadratic model)."""
    vx, vy = _edge_masks(problem.valid)
    dx, dy = _diff(theta)
    w = problem.smooth_w[:, None, None]
    if problem.smooth_kind == "l2":
        ox, oy = w * vx, w * vy
        cost = jnp.sum(ox * dx**2) + jnp.sum(oy * dy**2)
        return cost, (ox, oy)
    eps = problem.tv_eps
    rx, ry = jnp.sqrt(dx**2 + eps**2), jnp.sqrt(dy**2 + eps**2)
    cost = 2 * (jnp.sum(w * vx * (rx - eps)) + jnp.sum(w * vy * (ry - eps)))
    return cost, (w * vx / rx, w * vy / ry)


def _smooth_cost(problem: _Problem, theta: Array) -> Array:
    if problem.smooth_kind is None:
        return jnp.zeros((), theta.dtype)
    return _smooth_cost_and_weights(problem, theta)[0]


# ------------------------------------------------------------------------------------------------
# the smoothness-coupled step
# ------------------------------------------------------------------------------------------------


def _smooth_solve(a_hat: Array, s: Array, weights: tuple[Array, Array], arrow,
                  c_hat: Array | None, b_hat: Array | None, rhs_m: Array, rhs_g: Array | None,
                  rtol: Array, max_steps: int):
    """The smoothness-coupled damped system of :func:`fitting._maps_step._solve_step`, solved in
    its scaled variables: ``(A^ + S D^T Omega D S) x = rhs`` with the pixel blocks ``a_hat``,
    the Marquardt scaling ``s``, the edge weights ``weights`` = (omega_x, omega_y) and, with
    globals, the coupling ``c_hat`` and the globals' block ``b_hat``; preconditioned by the
    exact inverse of the block-arrow part ``arrow``. Returns ``(xm, xg, solve_failed)``
    (``xg`` None without globals)."""
    g = c_hat is not None
    ox, oy = weights

    def matvec(x):
        xm_, xg_ = x if g else (x, None)
        ex, ey = _diff(s * xm_)
        ym = spd_matvec(a_hat, xm_) + s * _diff_t(ox * ex, oy * ey)
        if not g:
            return ym
        ym = ym + jnp.tensordot(xg_, c_hat, axes=((0,), (1,)))
        yg = jnp.tensordot(c_hat, xm_, axes=((0, 2, 3), (0, 1, 2))) + b_hat @ xg_
        return ym, yg

    def precond(x):
        return arrow_apply(arrow, *x) if g else arrow_apply(arrow, x, None)[0]

    rhs = (rhs_m, rhs_g) if g else rhs_m
    # Our own PCG, not lineax.CG: lineax's breakdown test scales with the number of
    # unknowns and fires on this well-posed system in float32 from about 64 x 64 on (see
    # _maps_linalg.pcg). A breakdown before the first step (non-finite inputs) leaves the
    # step 0: the solve has failed, and the caller must not read the zero step as converged.
    sol = pcg(matvec, precond, rhs, rtol=rtol, max_steps=max_steps)
    xm, xg = sol.x if g else (sol.x, None)
    solve_failed = sol.breakdown & (sol.steps <= 1)
    return xm, xg, solve_failed
