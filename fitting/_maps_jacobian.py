"""The Jacobian of the maps fit's residuals, never formed (see "Structure" in ``fitting/_maps.py``):
the K map columns of every pixel's block from K comb JVPs, the globals' columns from one probe
JVP each (per light along the light axis), and the products with them that the steps need: the
coupling blocks ``C_p``, ``B``, ``J_g^T r`` and ``J_g dg``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._maps_linalg import sum0
from ._maps_setup import _Problem

# ------------------------------------------------------------------------------------------------
# Jacobians
# ------------------------------------------------------------------------------------------------


def _comb(k: int, shape: tuple[int, ...], dtype, scale: Array | None = None) -> Array:
    """(K, K, *shape): tangent k is 1 (or ``scale[k]``) in channel k at every pixel."""
    eye = jnp.eye(k, dtype=dtype).reshape((k, k) + (1,) * len(shape))
    t = jnp.broadcast_to(eye, (k, k) + shape)
    return t if scale is None else t * scale[None]


def _push(lin: Callable, tangents: Array) -> Array:
    """``stack([lin(t) for t in tangents])``: one JVP per tangent, unrolled. (``vmap(lin)``
    computes the same thing; on the CPU backend it is about 5x slower here, measured at
    256 x 256 x 8 images, because the batched transposes of the planar layout do not fuse.)"""
    return jnp.stack([lin(t) for t in tangents])


def _linearize(problem: _Problem, tm: Array, tg: Array):
    """Residuals (R, H, W), map Jacobian columns (K, R, H, W), global probes (Q, R, H, W)."""
    k = problem.n_channels
    r, lin = jax.linearize(lambda x: problem.residual(x, tg), tm)
    jm = _push(lin, _comb(k, tm.shape[1:], tm.dtype))
    if problem.n_globals == 0:
        return r, jm, None
    _, lin_g = jax.linearize(lambda y: problem.residual(tm, y), tg)
    probes = jnp.asarray(np.array(problem.probes), tg.dtype)
    if len(problem.probes) <= 16:
        jp = _push(lin_g, probes)
    else:  # many shared globals: a compiled loop, 8 JVPs at a time
        jp = jax.lax.map(lin_g, probes, batch_size=8)
    return r, jm, jp


class _GlobalBlocks(NamedTuple):
    c: Array  # (K, G, H, W)
    b: Array  # (G, G)
    grad: Array  # (G,)


def _global_blocks(problem: _Problem, jm: Array, jp: Array, r: Array) -> _GlobalBlocks:
    """C_p = J_m,p^T J_g,p (K, G, H, W), B = J_g^T J_g (G, G), J_g^T r (G,).

    Column j of J_g is probe ``probe_of[j]`` on the residual rows ``row_mask[j]`` (static), so
    C is a sum over those rows only: 3 rows for a light's own coordinate, all rows for a shared
    global. Nothing of size G x R x P is formed.
    """
    mask = np.array(problem.row_mask, bool)
    probe_of = problem.probe_of
    cols = []
    for j, q in enumerate(probe_of):
        rows = np.flatnonzero(mask[j])
        acc = jm[:, rows[0]] * jp[q, rows[0]][None]
        for i in rows[1:]:
            acc = acc + jm[:, i] * jp[q, i][None]
        cols.append(acc)
    c = jnp.stack(cols, axis=1)
    maskf = jnp.asarray(mask, jp.dtype)
    idx = jnp.asarray(np.array(probe_of, int))
    b_q = jnp.einsum("qrhw,prhw->qpr", jp, jp)
    b = jnp.sum(b_q[idx][:, idx] * maskf[:, None, :] * maskf[None, :, :], axis=-1)
    g_q = jnp.einsum("qrhw,rhw->qr", jp, r)
    grad = jnp.sum(g_q[idx] * maskf, axis=-1)
    return _GlobalBlocks(c, b, grad)


def _global_apply(problem: _Problem, jp: Array, dg: Array) -> Array:
    """J_g dg as planar residuals (R, H, W)."""
    mask = jnp.asarray(np.array(problem.row_mask), jp.dtype)
    idx = jnp.asarray(np.array(problem.probe_of, int))
    coef = jnp.zeros((jp.shape[0], mask.shape[1]), jp.dtype).at[idx].add(mask * dg[:, None])
    return sum0(jp * coef[:, :, None, None])


def _global_probes_at(problem: _Problem, tm: Array, tg: Array) -> Array:
    _, lin_g = jax.linearize(lambda y: problem.residual(tm, y), tg)
    probes = jnp.asarray(np.array(problem.probes), tg.dtype)
    if len(problem.probes) <= 16:
        return _push(lin_g, probes)
    return jax.lax.map(lin_g, probes, batch_size=8)
