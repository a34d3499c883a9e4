"""Per-pixel material maps: recover kd, ks and shininess maps (and, optionally, the lights).

The problem
-----------
A fixed view (one G-buffer, sample shape (H, W)) is shaded under several lighting conditions
(``images="per_light"``: one image per light of the scene, the way photometric stereo captures
data; ``images="combined"``: one image with all the lights). The free parameters are selected
with ``free=`` in the equinox ``tree_at`` idiom, e.g.
``free=lambda s: (s.material.kd, s.material.ks, s.material.shininess, s.lights[0].position)``
(``lambda s, g: (g.albedo, ...)`` reaches the G-buffer's albedo). Each selected leaf is either

* a **per-pixel map**: shape ``(H, W, c)``, the G-buffer's sample shape plus one channel axis
  (kd (H, W, 3), ks (H, W, 1), shininess (H, W, 1): K = 5 unknowns per pixel), or
* a **global**: anything else (a light position (N, 3), a scalar ks, ...): G unknowns in all.

The cost is (sums over the pixels p in the mask, images n and colour channels; no 1/2)::

    F = sum_{n,p,c} (I_npc(theta) - T_npc)^2                        data
      + sum_k w_k sum_p (theta_pk - theta0_pk)^2                    prior (optional)
      + sum_k s_k sum_{edges pq} (theta_pk - theta_qk)^2            L2 smoothness, or
      + 2 sum_k s_k sum_{edges pq} (sqrt(d_pqk^2 + eps^2) - eps)    TV (Charbonnier) smoothness

where the edges join 4-neighbours inside the mask and d_pqk = theta_pk - theta_qk, physical
values. Constraints, by field name as in the global fit: kd (and albedo) in (0, 1), ks, ka,
emissive and light colours >= 0, shininess >= 1, positions and directions free.

Structure: 5 JVPs give every pixel's block
------------------------------------------
With the lights known, pixel p's residuals depend on pixel p's unknowns only: the Jacobian is
block diagonal, one (3 n_images) x K block per pixel. All blocks come from **K forward-mode
JVPs**: the tangent "channel k of every map at every pixel at once" returns, at pixel p,
column k of pixel p's block (one ``jax.linearize``, then the K tangents). The full Jacobian,
(3 n P) x (K P), is never formed; stored are the K columns of all blocks, (K, 3 n, H, W), and
the (K, K, H, W) normal matrices. Everything per pixel is *planar* (pixels on the last axes) and
the K x K algebra is unrolled over K (``_maps_linalg``), so each scalar operation is one
vectorised operation over all pixels; without smoothness only the pixels inside the mask are
solved for (as a (1, P) G-buffer).

A global that belongs to light j of a ``per_light`` problem (its position) only changes image j,
so the comb trick works along the light axis too: one JVP per coordinate (3 for the positions of
8 lights), and light j's column is image j of that JVP. Other globals take one JVP each.

The solver: a thin Levenberg-Marquardt layer beside optimistix
----------------------------------------------------------------
``optx.LevenbergMarquardt`` has ONE scalar trust region (one damping, one accept/reject decision)
for the whole problem, and reaches the Jacobian only through a lineax operator. For 43,000
independent pixel problems that means every pixel moves with the step size of the worst one: one
badly-behaved highlight pixel rejects the step of all the others (measured with one decision for
all pixels on the joint problem, 32 x 32, lights 0.3 off: steps were rejected until the damping
reached 2e3, after which the cost fell by 0.2% in 25 iterations). The layer here keeps
optimistix's algorithm (Gauss-Newton with Marquardt-scaled Levenberg-Marquardt damping, Nielsen's
damping update, Cauchy-style termination on the step size, ``throw=True`` raising on
non-convergence) and vectorises the *globalisation*:

* **per pixel** (no smoothness): every pixel has its own damping, gain ratio and accept/reject
  decision; a converged pixel stops moving. Each iteration linearises at the candidate point, so
  an accepted pixel's next block is already there (a block depends on its own pixel only).
* **steps in physical coordinates** with a fraction-to-the-boundary rule (each pixel's step is
  scaled so that no value moves more than 90% of the way to its bound). Gauss-Newton steps in the
  sigmoid/softplus coordinates of the global fit stall pixels at a saturated kd = 1: the linear
  model in u is poor there (measured: 115 of 22,188 constrained pixels at 256 x 256, errors up to
  75x; none with physical steps).
* **initialisation by variable projection**: the image is affine in (Ke, Ka, Kd, Ks) and only the
  Ks term depends on the shininess, so for each value of a fine shininess grid (32 values,
  1.19 apart, one render each) every pixel's coefficients are an exact linear least-squares
  solve; the best candidate per pixel, refined at the parabola vertices of the two lowest local
  minima, starts the iterations. The per-pixel problems are multimodal (narrow specular lobes):
  with a coarse grid (7 values, factor 2) 2 of 161 constrained pixels at 32 x 32 x 4 ended in
  spurious minima (costs 1e-7 to 1e-6 where the truth has 0), and 1 of 22,188 at 256 x 256 x 8
  (ks = 53 instead of 0.7); with the fine grid and the vertices none did.
* **globals by variable projection** (``_outer_iterate``): a Gauss-Newton step of the globals on
  the reduced (Schur-complement) system, formed from the *projected* global columns
  ``E_p = J_g,p - J_m,p A_p^-1 C_p`` (``S = sum E_p^T E_p``; the textbook ``B - C^T A^-1 C``
  cancels catastrophically in float32, where it made the light positions converge linearly), the
  maps warm-started by their linear response, then re-solved per pixel (after the per-pixel
  search again when the globals moved by more than 0.1%), and the globals accepted on the cost F
  of the pixels the data constrain. Convergence is quadratic in float64 (light positions to 1e-14
  from 0.3 units off in 12 steps at 32 x 32).
* **smoothness** couples neighbours and breaks the block structure. Its normal-matrix part
  ``D^T Omega D`` (D the forward differences, Omega the edge weights) is applied matrix-free and
  the damped system is solved with ``lineax.CG``, preconditioned by the exact inverse of its
  block-arrow part (the pixel blocks with the smoothness diagonal added, globals by Schur
  complement): block-Jacobi. Accept/reject is then one decision on F (monotone), after a first
  solve without smoothness. TV uses iteratively reweighted least squares (the Charbonnier term
  majorised by ``omega d^2``, ``omega = s / sqrt(d0^2 + eps^2)``): it converges slowly (hundreds
  of iterations at 32 x 32); L2 converges in tens.
* **termination** waits only for the pixels the data constrain at the current iterate (or that
  a prior / smoothness makes well posed): an unconstrained pixel crawls along its flat valley
  for ever and would hold every solve to ``max_steps``.

Shadows
-------
``visibility=`` (one (N_i, H, W) array per light module, as ``dl.shade`` takes it) multiplies
each light's diffuse and specular terms per pixel, held fixed: the model is ``render_images``
with it, so the JVPs, the grid initialisation (still affine in the coefficients), the Schur
step and the conditioning see it without change; compaction gathers it with the pixels. A
pixel a light does not reach (``V = 0``) gets no information from that light's image and
counts one lit image less.

What the data constrain
-----------------------
Each pixel's Jacobian ``J_rel`` with respect to relative changes of its physical parameters (the
fitted blocks times ``max(|theta_pk|, 0.01)``; the globals held at their fitted values):
``sigma_min`` is its smallest singular value (inverse iteration on the 5 x 5 Gram matrix): the
smallest change, in radiance summed over all images, that a 100% change of any combination of
the pixel's parameters produces. ``condition`` is ``sigma_max / sigma_min``; ``lit_images`` the
number of images whose part of ``J_rel`` exceeds ``constrained_tol``. A pixel is ``constrained``
when ``sigma_min > constrained_tol`` and it is lit in at least 4 images (with shininess free): a
pixel lit in 3 has a square system for the 3 unknowns the colour channels share and can have
several exact solutions, which no local measure sees. A pixel no light reaches has ``J_rel = 0``
exactly, ``sigma_min = 0``; without smoothness or prior its values stay as given, with the L2
smoothness they become the mean of their neighbours (the discrete harmonic interpolation of the
lit surroundings), with a prior they become the prior.

Where the parts are
-------------------
This module holds ``fit_maps`` and the jitted solve that strings the parts together; each part
is a module of its own, listed from the bottom (imports nothing of the others) to the top:

* ``_maps_linalg``: the unrolled K x K algebra on planar blocks, block-arrow solves, PCG;
* ``_maps_setup``: constraints by field name, the free leaves and their layout, the model
  (``render_images``, ``_Problem``), input checks, ``_build_problem``;
* ``_maps_jacobian``: the comb JVPs (map blocks), the globals' probes and coupling blocks;
* ``_maps_smooth``: the smoothness term and the smoothness-coupled PCG solve of a step;
* ``_maps_step``: the per-pixel Levenberg-Marquardt step and iteration (``_solve_step``,
  ``_iterate``, ``_run_maps``);
* ``_maps_init``: the initialisation by variable projection over a shininess grid;
* ``_maps_lights``: the globals' reduced step and the outer loop around per-pixel solves;
* ``_maps_result``: ``MapsRESULTS``, ``MapsResult``, conditioning, ``map_conditioning``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import difflight as dl

from ._maps_init import _grid_init
from ._maps_lights import _Outer, _outer_iterate
from ._maps_result import MapConditioning as MapConditioning
from ._maps_result import MapsResult as MapsResult
from ._maps_result import MapsRESULTS as MapsRESULTS
from ._maps_result import _conditioning_from, _constrained, _default_min_lit
from ._maps_result import map_conditioning as map_conditioning
from ._maps_setup import (
    _build_problem,
    _check_inputs,
    _check_visibility,
    _compacted,
    _Problem,
    _weight,
)
from ._maps_setup import render_images as render_images
from ._maps_step import _global_prior_cost, _init_state, _Options, _run_maps

__all__ = ["fit_maps", "MapsResult", "MapsRESULTS", "map_conditioning", "MapConditioning",
           "render_images"]


# ------------------------------------------------------------------------------------------------
# the whole solve
# ------------------------------------------------------------------------------------------------


@eqx.filter_jit
def _solve(problem: _Problem, tm0: Array, tg0: Array, opts: _Options, throw: bool):
    """Initialisation, the maps (and globals) loops, the result code and the conditioning."""
    if opts.grid is not None and problem.n_globals == 0:  # (with globals: in every step)
        tm0 = jnp.where(problem.valid[None], _grid_init(problem, tm0, tg0, opts.grid), tm0)
    if problem.smooth_kind is not None:
        # Smoothness couples the pixels, and the coupled solver accepts or rejects a step for
        # all pixels at once: from a poor start one bad pixel stalls everyone. So first solve
        # the separable problem (per-pixel acceptance), then add the smoothness.
        sep = dataclasses.replace(problem.freeze_globals(tg0) if problem.n_globals else problem,
                                  smooth_kind=None)
        tm0 = _run_maps(sep, tm0, None, opts.max_steps, opts).tm
    if problem.n_globals == 0:
        st = _run_maps(problem, tm0, None, opts.max_steps, opts)
        tg, finished, steps, outer_steps = tg0, st.finished, st.step - 1, jnp.array(0)
        stalled_g = failed_g = jnp.array(False)
    else:
        dt = tm0.dtype
        inner0 = _init_state(problem.freeze_globals(tg0), tm0, tg0[:0], opts)
        ost = _Outer(inner=inner0, tg=tg0,
                     jp=jnp.zeros((len(problem.probes),) + problem.targets.shape, dt),
                     lam_g=opts.lam0, nu_g=jnp.asarray(2.0, dt), polish=jnp.array(False),
                     stalled=jnp.array(False), failed=jnp.array(False),
                     finished=jnp.array(False), step=jnp.array(0), inner_steps=jnp.array(0))
        ost = jax.lax.while_loop(lambda o: (o.step <= opts.max_steps + 1) & ~o.finished,
                                 lambda o: _outer_iterate(problem, o, opts), ost)
        st, tg = ost.inner, ost.tg
        finished = ost.finished & st.finished
        steps, outer_steps = ost.inner_steps, ost.step - 2
        stalled_g, failed_g = ost.stalled, ost.failed
    unconverged = st.counts & (~st.done | st.stalled | st.failed)
    result = MapsRESULTS.where(
        st.failed | failed_g, MapsRESULTS.linear_solve_failed,
        MapsRESULTS.where(jnp.any(st.counts & st.stalled) | stalled_g, MapsRESULTS.stalled,
                          MapsRESULTS.where(finished, MapsRESULTS.successful,
                                            MapsRESULTS.max_steps_reached)))
    if throw:
        st = st._replace(tm=result.error_if(st.tm, result != MapsRESULTS.successful))
    cond = _conditioning_from(problem, st.tm, st.jm, opts.constrained_tol)
    cost = st.cost_total + _global_prior_cost(problem, tg)
    return st, tg, cond, jnp.sum(st.r**2), cost, result, unconverged, steps, outer_steps


# ------------------------------------------------------------------------------------------------
# the public entry point
# ------------------------------------------------------------------------------------------------


def fit_maps(
    scene: dl.Scene,
    gbuffer: dl.GBuffer,
    targets: Float[Array, "n h w 3"],
    *,
    free: Callable,
    images: Literal["per_light", "combined"] = "per_light",
    prior: Sequence[Any] | None = None,
    prior_weight: float | Sequence[float] = 0.0,
    smoothness: float | Sequence[float] = 0.0,
    smoothness_kind: Literal["l2", "tv"] = "l2",
    tv_eps: float = 1e-2,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 100,
    inner_steps: int = 5,
    cg_max_steps: int = 50,
    cg_rtol: float = 1e-4,
    constrained_tol: float = 1e-3,
    min_lit_images: int | None = None,
    init: Literal["grid", "given"] = "grid",
    shininess_grid: Sequence[float] = tuple(2.0 ** np.arange(0.25, 8.01, 0.25)),
    throw: bool = True,
    visibility: tuple | None = None,
) -> MapsResult:
    """Fit per-pixel material maps (and optionally global parameters) to several images.

    Minimises the cost F of the module docstring by a Levenberg-Marquardt method that exploits the
    per-pixel block structure (K JVPs per iteration for the maps, exact Schur complement for the
    globals, CG with a block-Jacobi preconditioner when smoothness couples the pixels).

    Args:
        scene: the scene; its free fields hold the initial guess (maps of shape (H, W, c)).
        gbuffer: the G-buffer, sample shape (H, W); its mask selects the pixels that count.
        targets: ``(n_images, H, W, 3)`` linear RGB images. With ``images="per_light"`` image i
            is lit by light i of the scene alone (the lights of all light modules, in order);
            with ``images="combined"`` there is one image (shape (H, W, 3) or (1, H, W, 3)).
        free: ``lambda s: (...)`` selecting the free fields of the scene, or
            ``lambda s, g: (...)`` to also reach the G-buffer (``g.albedo``). A field of shape
            (H, W, c) is a per-pixel map; any other field is a global unknown.
        images: ``"per_light"`` or ``"combined"``.
        prior: optional prior values, one per free field (None to skip a field), physical units,
            broadcastable to the field's shape. Adds ``prior_weight * (theta - prior)^2``.
        prior_weight: one weight for all fields or one per free field (>= 0).
        smoothness: weight(s) ``s_k`` of the smoothness term, per free *map* field or one for all
            (>= 0; 0 turns it off). Note the scale: shininess differences are in shininess units.
        smoothness_kind: ``"l2"`` (squared gradient) or ``"tv"`` (Charbonnier total variation).
        tv_eps: the Charbonnier ``eps`` of the TV term (physical units).
        rtol, atol: step tolerances: a pixel has converged when its proposed step satisfies
            ``|d theta_k| <= atol + rtol |theta_k|`` in every channel k (or when the predicted
            decrease is below 4 eps of its cost). Default ``0.1 sqrt(eps)`` of the dtype
            (3.5e-5 in float32, 1.5e-9 in float64).
        max_steps: maximum number of iterations (of the maps; with globals, of the globals, and
            of the first maps solve).
        inner_steps: with globals: maps iterations after each step of the globals.
        cg_max_steps, cg_rtol: the inner CG solve (smoothness only).
        constrained_tol: threshold on ``sigma_min`` for the ``constrained`` map.
        min_lit_images: the fewest lit images for ``constrained``; default 4 when a shininess map
            is free, else 1. ``sigma_min`` is a *local* measure: it cannot see a second, isolated
            exact solution. With shininess free, a pixel lit in only 3 images has 3 equations
            for the 3 unknowns the colour channels share (a brightness of kd, ks, shininess), a
            square nonlinear system that can have several exact roots (we find such pixels in
            the test problem: another (kd, ks, shininess) reproduces the data to 1e-30).
        init: ``"grid"`` (default): before the iterations, every pixel's material coefficients
            (kd, ks, ka, emissive maps) are solved for exactly, by linear least squares, with the
            given shininess and with each value of ``shininess_grid``, and the best candidate of
            each pixel is kept (variable projection; the given values are one of the candidates,
            so this never starts worse). This avoids the local minima of the specular lobe (a
            pixel drifting to shininess 1 and kd 1, where ``ks (N.H)`` mimics diffuse light).
            ``"given"``: start from the scene's values as they are.
        shininess_grid: the shininess values tried by ``init="grid"``.
        throw: raise if the solve has not converged within ``max_steps``, stalled, or a linear
            solve failed (as optimistix does; the error names the cause, see
            :class:`MapsRESULTS`); with ``throw=False`` the last iterate is returned with
            ``converged=False`` and ``result`` / ``message`` saying why.
        visibility: shadows the targets were seen with, as :func:`difflight.shade` takes them:
            a tuple with one ``(N_i, H, W)`` array (bool, or floats in [0, 1]: soft shadows)
            or ``None`` per light module of ``scene.lights``. ``V_i`` multiplies light i's
            diffuse and specular terms at each pixel (its ambient term stays unshadowed);
            with ``images="per_light"`` image j of the module is shaded with
            ``visibility[m][j]``. Held fixed (data, not differentiated). A pixel where a light
            is fully shadowed (``V = 0``) learns nothing about kd, ks, shininess from that
            light's image, so it counts one lit image less (``lit_images``, ``constrained``).
            ``None``: no shadows.

    Returns:
        A :class:`MapsResult`.
    """
    if smoothness_kind not in ("l2", "tv"):
        raise ValueError(
            f"fit_maps: smoothness_kind must be 'l2' or 'tv', got {smoothness_kind!r}")
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"fit_maps: max_steps must be an integer >= 1, got {max_steps!r}")
    if init not in ("grid", "given"):
        raise ValueError(f"fit_maps: init must be 'grid' or 'given', got {init!r}")
    if init == "grid" and (len(shininess_grid) == 0
                           or not all(np.isfinite(v) and v >= 1 for v in shininess_grid)):
        raise ValueError("fit_maps: shininess_grid must be a non-empty sequence of values >= 1, "
                         f"got {shininess_grid!r}")
    targets, valid = _check_inputs("fit_maps", scene, gbuffer, targets, images)
    visibility = given_visibility = _check_visibility("fit_maps", visibility, scene,
                                                      gbuffer.shape)
    smooth_on = any(_weight(v, "smoothness") > 0 for v in (
        smoothness if isinstance(smoothness, (list, tuple)) else [smoothness]))
    # Without smoothness the pixels are independent: solve only those inside the mask, as a
    # (1, P_valid) G-buffer (a third fewer pixels to shade on the test problem), and scatter the
    # results back.
    compact = None if smooth_on else np.flatnonzero(np.asarray(valid))
    model = (scene, gbuffer)
    if compact is not None:
        model, targets, prior, visibility = _compacted(model, targets, prior, gbuffer.shape,
                                                       compact, visibility)
    problem, tm0, tg0 = _build_problem(*model, targets, free, images, prior, prior_weight,
                                       smoothness, smoothness_kind, tv_eps, visibility)
    dtype = tm0.dtype
    default_tol = 0.1 * float(np.sqrt(np.finfo(dtype).eps))
    num = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    opts = _Options(
        rtol=num(default_tol if rtol is None else rtol),
        atol=num(default_tol if atol is None else atol),
        max_steps=jnp.asarray(int(max_steps)), cg_max_steps=int(cg_max_steps),
        cg_rtol=num(cg_rtol), lam0=num(1e-3),
        grid=None if init == "given" else num(np.asarray(shininess_grid, float)),
        constrained_tol=num(constrained_tol), inner_steps=jnp.asarray(int(inner_steps)),
    )
    st, tg, (sigma_min, condition, lit), data_cost, cost, result, unconverged, steps, outer = (
        _solve(problem, tm0, tg0, opts, throw))
    min_lit = _default_min_lit(problem) if min_lit_images is None else int(min_lit_images)
    fitted = jax.tree_util.tree_leaves(problem.with_physical(st.tm, tg))
    flat, treedef = jax.tree_util.tree_flatten((scene, gbuffer))
    for leaf in problem.leaves:
        value = fitted[leaf.index]
        if compact is not None and leaf.is_map:
            full = flat[leaf.index]
            value = full.reshape((-1,) + full.shape[2:]).at[compact].set(
                value[0].astype(full.dtype)).reshape(full.shape)
        flat[leaf.index] = value
    new_scene, new_gbuffer = jax.tree_util.tree_unflatten(treedef, flat)
    if compact is not None:
        sigma_min, condition, lit = (
            jnp.full(valid.shape, fill, x.dtype).reshape(-1).at[compact].set(x[0]).reshape(
                valid.shape) for x, fill in ((sigma_min, 0), (condition, jnp.inf), (lit, 0)))
        unconverged = jnp.zeros(valid.shape, bool).reshape(-1).at[compact].set(
            unconverged[0]).reshape(valid.shape)
    params = tuple(flat[leaf.index] for leaf in problem.leaves)
    return MapsResult(
        scene=new_scene, gbuffer=new_gbuffer, params=params,
        sigma_min=sigma_min, condition=condition, lit_images=lit,
        constrained=_constrained(valid, sigma_min, lit, constrained_tol, min_lit),
        cost=cost, data_cost=data_cost, iterations=steps, global_iterations=outer,
        converged=result == MapsRESULTS.successful, n_unconverged=jnp.sum(unconverged),
        result=result, visibility=given_visibility,
    )
