"""What the maps fit returns and what the data constrain (see "What the data constrain" in
``fitting/_maps.py``): ``MapsRESULTS`` (how a solve ended), ``MapsResult``, the per-pixel
conditioning of ``J_rel`` (``sigma_min``, ``condition``, ``lit_images``, ``constrained``) and
``map_conditioning``, which evaluates it at a scene's current values.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

import difflight as dl

from ._maps_jacobian import _comb, _push
from ._maps_linalg import block_gram, extreme_eigenvalues, sum0
from ._maps_setup import _build_problem, _check_inputs, _check_visibility, _Problem

__all__ = ["MapsResult", "MapsRESULTS", "map_conditioning", "MapConditioning"]

# ------------------------------------------------------------------------------------------------
# conditioning
# ------------------------------------------------------------------------------------------------


def _conditioning_from(problem: _Problem, theta: Array, jm: Array, tol: float):
    """Per-pixel (sigma_min, condition, lit_images) of ``J_rel = J diag(max(|theta|, 0.01))``."""
    scale = jnp.maximum(jnp.abs(theta), 1e-2)
    j = jm * scale[:, None]
    ev_min, ev_max = extreme_eigenvalues(block_gram(j, j))
    sigma_min, sigma_max = jnp.sqrt(ev_min), jnp.sqrt(ev_max)
    sigma_min = jnp.where(problem.valid, sigma_min, 0)
    ok = sigma_min > 0
    condition = jnp.where(ok, sigma_max / jnp.where(ok, sigma_min, 1), jnp.inf)
    sq = sum0(j**2)  # (R, H, W)
    n_images = sq.shape[0] // 3
    per_image = jnp.sqrt(jnp.stack([sq[3 * i] + sq[3 * i + 1] + sq[3 * i + 2]
                                    for i in range(n_images)]))
    lit = jnp.where(problem.valid, sum0((per_image > tol).astype(jnp.int32)), 0)
    return sigma_min, condition, lit


@eqx.filter_jit
def _conditioning(problem: _Problem, tm: Array, tg: Array, tol: float):
    _, lin = jax.linearize(lambda x: problem.residual(x, tg), tm)
    jm = _push(lin, _comb(problem.n_channels, tm.shape[1:], tm.dtype))
    return _conditioning_from(problem, tm, jm, tol)


def _default_min_lit(problem: _Problem) -> int:
    return 4 if any(leaf.is_map and leaf.kind == "shininess" for leaf in problem.leaves) else 1


# ------------------------------------------------------------------------------------------------
# the result
# ------------------------------------------------------------------------------------------------


class MapsRESULTS(eqx.Enumeration):
    """How a :func:`fit_maps` solve ended (``MapsResult.result``; its text is ``message``)."""

    successful = ""
    max_steps_reached = (
        "fit_maps: the solve did not converge within max_steps; raise max_steps or pass "
        "throw=False to get the last iterate (see MapsResult.converged)")
    stalled = (
        "fit_maps: the solve stalled: the Levenberg-Marquardt damping reached its cap (1e12) "
        "with no step accepted, while the steps of pixels the data constrain (or of the "
        "globals) were not small; the last accepted iterate is not a converged solution "
        "(see MapsResult.n_unconverged)")
    linear_solve_failed = (
        "fit_maps: the linear solve of a step failed (non-finite values, or the CG solve of the "
        "smoothness-coupled step broke down before its first step); the last accepted iterate "
        "is returned (pass throw=False to get it)")


class MapsResult(eqx.Module):
    """The result of :func:`fit_maps`.

    Attributes:
        scene: the scene with the fitted values in the free fields.
        gbuffer: the G-buffer (with the fitted albedo, if it was free).
        params: the fitted free fields, physical values, in the order ``free`` returned them.
        sigma_min: (H, W) smallest singular value of each pixel's Jacobian with respect to
            relative changes of its parameters (radiance units; 0 outside the mask and where no
            light reaches the pixel). See the docstring of ``fitting/_maps.py``.
        condition: (H, W) ``sigma_max / sigma_min`` of the same Jacobian (inf where
            ``sigma_min == 0``).
        lit_images: (H, W) int, the number of images in which the pixel's radiance responds to
            its parameters (``|J_rel|`` of that image above ``constrained_tol``; an image whose
            light the given ``visibility`` shadows at the pixel does not count).
        constrained: (H, W) bool, ``sigma_min > constrained_tol`` and
            ``lit_images >= min_lit_images``: the data pin the pixel down.
        cost: the final value of the whole cost F (data + prior + smoothness).
        data_cost: the final sum of squared residuals over all images.
        iterations: Levenberg-Marquardt iterations of the maps (summed over the inner solves of
            a joint fit).
        global_iterations: steps of the globals (joint fit; 0 otherwise).
        converged: whether every pixel that the data constrain (at the final iterate; every pixel
            when a prior or smoothness is on), and the globals, met a convergence criterion;
            ``result == MapsRESULTS.successful``.
        n_unconverged: number of such pixels that did not (a stalled pixel counts).
        result: a :class:`MapsRESULTS` item: ``successful``, ``max_steps_reached``,
            ``stalled`` (damping at its cap without an accepted step) or
            ``linear_solve_failed``; ``message`` is its text.
        visibility: the visibility the fit shaded with (``fit_maps(..., visibility=)``, checked:
            one (N_i, H, W) JAX array or ``None`` per light module), or ``None`` without
            shadows; ``render_images(result.scene, result.gbuffer, images, result.visibility)``
            gives the fitted images.
    """

    scene: dl.Scene
    gbuffer: dl.GBuffer
    params: tuple
    sigma_min: Float[Array, "h w"]
    condition: Float[Array, "h w"]
    lit_images: Array
    constrained: Bool[Array, "h w"]
    cost: Float[Array, ""]
    data_cost: Float[Array, ""]
    iterations: Array
    global_iterations: Array
    converged: Array
    n_unconverged: Array
    result: MapsRESULTS
    visibility: tuple | None = None

    @property
    def message(self) -> str:
        """Why the solve ended, in words ("" when it converged)."""
        return MapsRESULTS[self.result]


class MapConditioning(NamedTuple):
    """Per-pixel identifiability, all (H, W): see ``fitting/_maps.py`` and :class:`MapsResult`."""

    sigma_min: Float[Array, "h w"]
    condition: Float[Array, "h w"]
    lit_images: Array
    constrained: Bool[Array, "h w"]


def _constrained(valid, sigma_min, lit, tol, min_lit):
    return valid & (sigma_min > tol) & (lit >= min_lit)


def map_conditioning(
    scene: dl.Scene,
    gbuffer: dl.GBuffer,
    *,
    free: Callable,
    images: Literal["per_light", "combined"] = "per_light",
    constrained_tol: float = 1e-3,
    min_lit_images: int | None = None,
    visibility: tuple | None = None,
) -> MapConditioning:
    """How well the images of ``scene`` would pin down each pixel's free map values.

    The same per-pixel ``sigma_min`` / ``condition`` / ``constrained`` maps that
    :func:`fit_maps` returns, evaluated at the scene's current values (for example at the truth,
    to design an experiment: which pixels will a given set of lights constrain?). Global fields
    selected by ``free`` are held fixed. ``visibility``: shadows, as :func:`fit_maps` takes
    them (a light that does not reach a pixel tells nothing about it).
    """
    _, valid = _check_inputs("map_conditioning", scene, gbuffer, None, images)
    visibility = _check_visibility("map_conditioning", visibility, scene, gbuffer.shape)
    n = sum(m.count for m in scene.lights) if images == "per_light" else 1
    dummy = jnp.zeros((n,) + gbuffer.shape + (3,), jnp.result_type(float))
    problem, tm, tg = _build_problem(scene, gbuffer, dummy, free, images,
                                     visibility=visibility)
    sigma_min, condition, lit = _conditioning(problem, tm, tg,
                                              jnp.asarray(constrained_tol, tm.dtype))
    min_lit = _default_min_lit(problem) if min_lit_images is None else int(min_lit_images)
    return MapConditioning(sigma_min, condition, lit,
                        _constrained(valid, sigma_min, lit, constrained_tol, min_lit))
