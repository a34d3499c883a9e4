"""Batched small-matrix algebra for the per-pixel solver, in *planar* layout (private).

Every per-pixel quantity keeps the pixel axes LAST: a field of K x K matrices over an (H, W) image
is an array ``(K, K, H, W)``, a field of K-vectors is ``(K, H, W)``. The K x K factorisations and
solves below are unrolled in Python over the (small, static) K, so each scalar operation of the
algorithm is one vectorised operation over all pixels. On a CPU this is much faster than a batch of
tiny LAPACK calls (``jnp.linalg.solve`` on ``(H*W, 5, 5)``), and it is the same layout difflight's
forward model uses (``difflight._numerics``: components first, samples last).

The arrow system of the joint fit (per-pixel unknowns ``x_p``, global unknowns ``x_g``)::

    [ A_1            C_1 ] [x_1]   [b_1]
    [      ...       ... ] [...] = [...]
    [           A_P  C_P ] [x_P]   [b_P]
    [ C_1^T ... C_P^T  B ] [x_g]   [b_g]

is solved exactly by eliminating the pixel blocks (the Schur complement of bundle adjustment):
``S = B - sum_p C_p^T A_p^-1 C_p``, ``S x_g = b_g - sum_p C_p^T A_p^-1 b_p``, then
``x_p = A_p^-1 (b_p - C_p x_g)``. Cost: O(P K^2 (K + G)) flops and O(P K G) memory; nothing of
size (P K) x (P K) is ever formed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg  # noqa: F401
from jaxtyping import Array, Float

__all__ = [
    "cholesky", "cholesky_solve", "spd_matvec", "ArrowFactor", "arrow_factor", "arrow_apply",
    "arrow_solve", "block_gram", "block_tdot", "block_dot", "sum0", "max0", "min0",
    "extreme_eigenvalues", "PCGResult", "pcg",
]


def cholesky(a: Float[Array, "k k *b"]) -> list[list[Array]]:
    """Lower Cholesky factors ``L L^T = a`` of a field of symmetric K x K matrices.

    Returns the factor as nested lists ``L[i][j]`` (``j <= i``) of ``(*b)`` arrays. Pivots are
    floored at the dtype's smallest normal number, so a matrix that is not positive definite gives
    a finite (meaningless) factor instead of NaN; the LM acceptance test rejects such steps.
    """
    k = a.shape[0]
    tiny = jnp.finfo(a.dtype).tiny
    factor: list[list[Array]] = [[None] * k for _ in range(k)]  # type: ignore[list-item]
    for j in range(k):
        pivot = a[j, j]
        for m in range(j):
            pivot = pivot - factor[j][m] ** 2
        d = jnp.sqrt(jnp.maximum(pivot, tiny))
        factor[j][j] = d
        for i in range(j + 1, k):
            s = a[i, j]
            for m in range(j):
                s = s - factor[i][m] * factor[j][m]
            factor[i][j] = s / d
    return factor


def cholesky_solve(factor: list[list[Array]], b: Float[Array, "k ..."]) -> Float[Array, "k ..."]:
    """Solve ``L L^T x = b`` with the factor from :func:`cholesky`.

    ``b`` is ``(K, *r)`` where the factor's ``(*b)`` broadcasts against ``*r`` (so several
    right-hand sides per pixel are ``(K, m, H, W)``).
    """
    k = len(factor)
    y = []
    for i in range(k):
        s = b[i]
        for m in range(i):
            s = s - factor[i][m] * y[m]
        y.append(s / factor[i][i])
    x: list[Array] = [None] * k  # type: ignore[list-item]
    for i in reversed(range(k)):
        s = y[i]
        for m in range(i + 1, k):
            s = s - factor[m][i] * x[m]
        x[i] = s / factor[i][i]
    return jnp.stack(x)


def spd_matvec(a: Float[Array, "k k *b"], x: Float[Array, "k ..."]) -> Float[Array, "k ..."]:
    """``(a x)_p`` for a field of K x K matrices and K-vectors (planar)."""
    acc = a[:, 0] * x[0][None]
    for i in range(1, a.shape[1]):
        acc = acc + a[:, i] * x[i][None]
    return acc


class ArrowFactor(NamedTuple):
    """The factorised block-arrow matrix: per-pixel Cholesky factors, A^-1 C and chol(S)."""

    factor: list
    c: Array | None  # (K, G, *b)
    ainv_c: Array | None  # (K, G, *b)
    schur_chol: Array | None  # (G, G) lower Cholesky factor of the Schur complement


def arrow_factor(
    a: Float[Array, "k k *b"], c: Float[Array, "k g *b"] | None, b: Float[Array, "g g"] | None
) -> ArrowFactor:
    """Factorise the block-arrow system above (``a`` per-pixel SPD blocks, ``c`` couplings to
    the G globals, ``b`` the global block; ``c = b = None`` without globals)."""
    factor = cholesky(a)
    if c is None or c.shape[1] == 0:
        return ArrowFactor(factor, None, None, None)
    axes = (0,) + tuple(range(2, a.ndim))
    ainv_c = cholesky_solve(factor, c)  # (K, G, *b)
    schur = b - jnp.tensordot(c, ainv_c, axes=(axes, axes))
    schur = 0.5 * (schur + schur.T)
    return ArrowFactor(factor, c, ainv_c, jnp.linalg.cholesky(schur))


def arrow_apply(
    f: ArrowFactor, rhs_p: Float[Array, "k ..."], rhs_g: Float[Array, " g"] | None
) -> tuple[Float[Array, "k ..."], Float[Array, " g"] | None]:
    """Solve with a factorised arrow matrix: returns ``(x_p (K, *b), x_g (G,) or None)``."""
    y = cholesky_solve(f.factor, rhs_p)
    if f.c is None:
        return y, None
    axes = (0,) + tuple(range(1, y.ndim))
    caxes = (0,) + tuple(range(2, f.c.ndim))
    reduced = rhs_g - jnp.tensordot(f.c, y, axes=(caxes, axes))
    x_g = jax.scipy.linalg.cho_solve((f.schur_chol, True), reduced)
    return y - jnp.tensordot(x_g, f.ainv_c, axes=((0,), (1,))), x_g


def arrow_solve(
    a: Float[Array, "k k *b"],
    c: Float[Array, "k g *b"] | None,
    b: Float[Array, "g g"] | None,
    rhs_p: Float[Array, "k ..."],
    rhs_g: Float[Array, " g"] | None,
) -> tuple[Float[Array, "k ..."], Float[Array, " g"] | None]:
    """Exact solve of the block-arrow system above by the Schur complement.

    Args:
        a: (K, K, *b) per-pixel blocks ``A_p``, symmetric positive definite.
        c: (K, G, *b) couplings ``C_p`` between pixel p's unknowns and the G globals, or None.
        b: (G, G) global block ``B``, or None (no globals).
        rhs_p: (K, *b) per-pixel right-hand sides ``b_p``.
        rhs_g: (G,) global right-hand side ``b_g``, or None.

    Returns:
        ``(x_p (K, *b), x_g (G,) or None)``.
    """
    return arrow_apply(arrow_factor(a, c, b), rhs_p, rhs_g)


# Products of per-pixel Jacobian blocks stored planar: J is (K, R, *b), column k of every pixel's
# R x K block. Reductions over the leading (K or R) axes are unrolled into chains of elementwise
# multiply-adds over whole pixel planes: XLA's CPU backend fuses these into one vectorised loop,
# while a ``jnp.sum(..., axis=0)`` or a dot_general with the pixels as batch dimensions runs
# 5-30x slower here (measured on 256 x 256: 35 ms against 0.2-1.2 s for J^T J).


def sum0(x: Array) -> Array:
    """``x.sum(axis=0)`` as an unrolled chain of adds (see above)."""
    acc = x[0]
    for i in range(1, x.shape[0]):
        acc = acc + x[i]
    return acc


def max0(x: Array) -> Array:
    """``x.max(axis=0)``, unrolled."""
    acc = x[0]
    for i in range(1, x.shape[0]):
        acc = jnp.maximum(acc, x[i])
    return acc


def min0(x: Array) -> Array:
    """``x.min(axis=0)``, unrolled."""
    acc = x[0]
    for i in range(1, x.shape[0]):
        acc = jnp.minimum(acc, x[i])
    return acc


def block_gram(a: Float[Array, "k r *b"], b: Float[Array, "l r *b"]) -> Float[Array, "k l *b"]:
    """``(A_p^T B_p)`` for every pixel: (K, R, *b), (L, R, *b) -> (K, L, *b)."""
    acc = a[:, None, 0] * b[None, :, 0]
    for r in range(1, a.shape[1]):
        acc = acc + a[:, None, r] * b[None, :, r]
    return acc


def block_tdot(a: Float[Array, "k r *b"], r: Float[Array, "r ..."]) -> Float[Array, "k ..."]:
    """``A_p^T r_p`` for every pixel: (K, R, *b), (R, *b) -> (K, *b)."""
    acc = a[:, 0] * r[0]
    for i in range(1, a.shape[1]):
        acc = acc + a[:, i] * r[i]
    return acc


def block_dot(a: Float[Array, "k r *b"], x: Float[Array, "k ..."]) -> Float[Array, "r ..."]:
    """``A_p x_p`` for every pixel: (K, R, *b), (K, *b) -> (R, *b)."""
    acc = a[0] * x[0][None]
    for k in range(1, a.shape[0]):
        acc = acc + a[k] * x[k][None]
    return acc


def extreme_eigenvalues(a: Float[Array, "k k *b"], iters: int = 30) -> tuple[Array, Array]:
    """(smallest, largest) eigenvalue of a field of symmetric positive semidefinite matrices.

    Rayleigh quotients after ``iters`` steps of inverse iteration (on ``a + delta I``, with
    ``delta = eps * trace``, through the unrolled Cholesky factor) and of power iteration. Both
    are upper/lower bounds that converge geometrically; where the two smallest eigenvalues are
    close the estimate lies between them. Planar and vectorised over the pixels, unlike a batch
    of LAPACK ``syevd`` calls (10-100x faster here at 256 x 256 x 5 x 5). A zero matrix gives 0.
    """
    k = a.shape[0]
    dt = a.dtype
    trace = sum0(jnp.stack([a[i, i] for i in range(k)]))
    delta = jnp.finfo(dt).eps * jnp.maximum(trace, jnp.finfo(dt).tiny)
    eye = jnp.eye(k, dtype=dt).reshape((k, k) + (1,) * (a.ndim - 2))
    factor = cholesky(a + eye * delta)
    start = jnp.asarray([(-0.7) ** i for i in range(k)], dt).reshape((k,) + (1,) * (a.ndim - 2))

    def normalise(v):
        return v * jax.lax.rsqrt(jnp.maximum(sum0(v * v), jnp.finfo(dt).tiny))

    def rayleigh(v):
        return sum0(v * spd_matvec(a, v))

    def body(_, vw):
        v, w = vw
        return normalise(cholesky_solve(factor, v)), normalise(spd_matvec(a, w))

    v0 = normalise(jnp.broadcast_to(start, (k,) + a.shape[2:]))
    v, w = jax.lax.fori_loop(0, iters, body, (v0, v0))  # a loop, not unrolled: compile time
    return jnp.maximum(rayleigh(v), 0), jnp.maximum(rayleigh(w), 0)


# ------------------------------------------------------------------------------------------------
# preconditioned conjugate gradients
# ------------------------------------------------------------------------------------------------


class PCGResult(NamedTuple):
    """What :func:`pcg` returns."""

    x: Any  # the solution, same pytree structure as b
    steps: Array  # () int: CG iterations taken
    converged: Array  # () bool: the tolerance was met
    breakdown: Array  # () bool: stopped because p^T A p <= 0 or a value was not finite


def _tree_dot(u, v) -> Array:
    return sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(u),
                                             jax.tree_util.tree_leaves(v), strict=True))


def _tree_all(f, *trees) -> Array:
    return jnp.all(jnp.stack([jnp.all(f(*leaves)) for leaves in zip(
        *(jax.tree_util.tree_leaves(t) for t in trees), strict=True)]))


def pcg(matvec: Callable, precond: Callable, b: Any, *, rtol: Array, max_steps: int,
        stabilise_every: int = 10) -> PCGResult:
    """Solve ``A x = b`` by preconditioned conjugate gradients, from ``x = 0``.

    ``A`` (``matvec``) must be symmetric positive definite and ``M^-1`` (``precond``) symmetric
    positive definite; both act on pytrees shaped like ``b``. The recurrence is the textbook one
    (Saad, Iterative Methods, alg. 9.1): ``alpha = r^T z / p^T A p``, ``x += alpha p``,
    ``r -= alpha A p``, ``z = M^-1 r``, ``p = z + (r^T z)_new / (r^T z)_old p``, with the
    residual recomputed as ``b - A x`` every ``stabilise_every`` steps.

    Stops when ``|r_i| <= rtol |b_i|`` and ``|alpha p_i| <= rtol |x_i|`` for every element i
    (the criterion of ``lineax.CG`` with ``atol = 0``), after ``max_steps`` steps, or at a
    *breakdown*: ``p^T A p <= 0`` or a non-finite inner product. At a breakdown the last iterate
    (finite, and for a positive definite A a descent direction of ``x^T A x / 2 - b^T x``, like
    every CG iterate from 0) is returned; a breakdown at the first step returns ``x = 0``.

    Why not ``lineax.CG``: its breakdown test (lineax 0.1.1) is
    ``|p^T A p| > 100 rcond r^T z`` with ``rcond = 2 eps n`` (n unknowns), i.e. it requires
    the Rayleigh quotient ``p^T A p / p^T M p`` (which is ``>= lambda_min(M^-1 A)``) to exceed
    ``200 eps n``. For a block-Jacobi preconditioner that quotient lies in (0, 2) by
    construction; in float32 ``200 eps n`` is 1.95 for 128 x 128 x 5 unknowns, so lineax
    returned NaN at its first step (measured quotient 1.18).

    The system is solved for ``b / max|b|`` and the solution scaled back (exact: CG is linear
    in b), so the inner products of long float32 vectors neither underflow nor overflow.
    """
    leaves = jax.tree_util.tree_leaves(b)
    dt = jnp.result_type(*leaves)
    beta = jnp.max(jnp.stack([jnp.max(jnp.abs(x), initial=0.0) for x in leaves]))
    beta = jnp.where(jnp.isfinite(beta) & (beta > 0), beta, jnp.ones((), dt))
    b = jax.tree_util.tree_map(lambda v: v / beta, b)
    zero = jax.tree_util.tree_map(jnp.zeros_like, b)
    z0 = precond(b)
    gamma0 = _tree_dot(b, z0)

    def done(r, d, x):
        small_r = _tree_all(lambda ri, bi: jnp.abs(ri) <= rtol * jnp.abs(bi), r, b)
        small_d = _tree_all(lambda di, xi: jnp.abs(di) <= rtol * jnp.abs(xi), d, x)
        return small_r & small_d

    def body(carry):
        x, r, p, gamma, step, _, _ = carry
        q = matvec(p)
        curv = _tree_dot(p, q)
        ok = jnp.isfinite(curv) & (curv > 0) & jnp.isfinite(gamma) & (gamma > 0)
        alpha = jnp.where(ok, gamma / jnp.where(ok, curv, 1), 0)
        d = jax.tree_util.tree_map(lambda v: alpha * v, p)
        x_new = jax.tree_util.tree_map(jnp.add, x, d)
        step = step + 1
        r_new = jax.lax.cond(
            step % stabilise_every == 0,
            lambda: jax.tree_util.tree_map(jnp.subtract, b, matvec(x_new)),
            lambda: jax.tree_util.tree_map(lambda u, v: u - alpha * v, r, q))
        z = precond(r_new)
        gamma_new = _tree_dot(r_new, z)
        ok = ok & _tree_all(jnp.isfinite, x_new) & jnp.isfinite(gamma_new)
        ratio = gamma_new / jnp.where(ok, gamma, 1)
        p_new = jax.tree_util.tree_map(lambda u, v: u + ratio * v, z, p)
        conv = ok & (done(r_new, d, x_new) | (gamma_new <= 0))
        keep = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
            lambda u, v: jnp.where(ok, u, v), new, old)
        return (keep(x_new, x), keep(r_new, r), keep(p_new, p), jnp.where(ok, gamma_new, gamma),
                step, conv, ~ok)

    def cond(carry):
        *_, step, conv, broke = carry
        return (step < max_steps) & ~conv & ~broke

    init = (zero, b, z0, gamma0, jnp.zeros((), jnp.int32), gamma0 == 0, ~jnp.isfinite(gamma0))
    x, _, _, _, steps, conv, broke = jax.lax.while_loop(cond, body, init)
    x = jax.tree_util.tree_map(lambda v: v * beta, x)
    return PCGResult(x=x, steps=steps, converged=conv, breakdown=broke)
