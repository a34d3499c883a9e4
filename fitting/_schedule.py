"""Fewer pixels per step: a coarse-to-fine image pyramid and random pixel subsampling.

Both trade accuracy or robustness for time on top of :func:`fitting.fit`, without changing it:

* :func:`downsample` turns an observation of ``H x W`` pixels into one of
  ``(H // f) x (W // f)`` pixels. With ``method="mean"`` (default) a coarse pixel is a
  ``f x f`` block of fine pixels, kept only where every fine pixel of the block carries
  information, and

      target_c = mean(target),   normal_c = mean(normal) / |mean(normal)|,
      position_c = mean(position),   albedo_c = mean(albedo),   w_c = mean(w),
      V_c = mean(V)  (per light, a given visibility: the block's lit fraction)

  over the block: what a camera with ``f``-times larger pixels records, shaded at the block's
  mean geometry. Shading is nonlinear in the geometry, so the coarse problem's optimum is
  *biased* (by ``O(f^2 |d^2 I / dx^2|)`` per pixel); a fixed coarse fit stops at that bias.
  ``method="nearest"`` samples every array at the pixel ``(f // 2, f // 2)`` of each block
  instead: the same equation on fewer pixels, unbiased on exact data, but aliased on real
  images.
* :func:`fit_pyramid` fits the levels ``levels = (4, 2, 1)`` in turn, each warm-started from the
  scene the previous level fitted: the coarse levels are cheap (1/16 and 1/4 of the pixels) and
  take the solver most of the way; the last, full-resolution level removes their bias.
* :func:`subsample` keeps a uniformly random fraction of the informative pixels (a new mask;
  a given visibility is kept as it is),
  so every solver step shades and differentiates ``fraction`` of them. On exact data the
  optimum is unchanged; with noise the standard errors grow by about ``1 / sqrt(fraction)``.
"""

from __future__ import annotations

import dataclasses
import numbers
import time
from collections.abc import Callable, Sequence

import jax.numpy as jnp
import numpy as np

import difflight as dl

from ._problem import Observation, _as_observations
from ._solve import FitResult, History, fit

__all__ = ["downsample", "subsample", "fit_pyramid", "PyramidResult", "DOWNSAMPLE_METHODS"]

DOWNSAMPLE_METHODS = ("mean", "nearest")


def _informative(o: Observation) -> np.ndarray:
    """``(*batch,)`` booleans: the samples whose residual carries information (mask, w > 0)."""
    return np.any(np.asarray(o.scale) != 0, axis=-1)


def _rebuild(o: Observation, gbuffer: dl.GBuffer, target, scale, valid,
             visibility=None) -> Observation:
    """An :class:`Observation` with new arrays (``visibility``: one (N_i, *b) array or None per
    module, on the new samples) and the same lights and eye."""
    scale = np.asarray(scale, np.float64)
    return Observation(gbuffer, np.asarray(target), mask=np.asarray(valid, bool),
                       weight=np.where(valid[..., None], scale * scale, 0.0), lights=o.lights,
                       eye=np.asarray(o.eye), visibility=visibility)


def _per_light(visibility, reduce):
    """Each (N, H, W) visibility through ``reduce`` of (H, W, N) arrays (None kept)."""
    if visibility is None:
        return None
    return tuple(None if v is None else np.moveaxis(
        reduce(np.moveaxis(np.asarray(v, np.float64), 0, -1)), -1, 0) for v in visibility)


def _same_container(original, observations: tuple[Observation, ...]):
    """One observation back when one was given (an Observation or a pair), else a tuple."""
    if isinstance(original, Observation) or (
            isinstance(original, tuple) and len(original) == 2
            and isinstance(original[0], dl.GBuffer)):
        return observations[0]
    return observations


def _check_factor(factor) -> int:
    if isinstance(factor, bool) or not isinstance(factor, numbers.Integral) or factor < 1:
        raise ValueError(f"factor: expected an integer >= 1, got {factor!r}")
    return int(factor)


def _blocks(x: np.ndarray, f: int) -> np.ndarray:
    """``(H, W, ...)`` cropped to multiples of ``f`` and split into ``(H//f, W//f, f*f, ...)``."""
    h, w = x.shape[0] // f, x.shape[1] // f
    x = x[:h * f, :w * f]
    x = x.reshape((h, f, w, f) + x.shape[2:])
    x = np.moveaxis(x, 2, 1)  # (h, w, f, f, ...)
    return x.reshape((h, w, f * f) + x.shape[4:])


def _downsample_one(o: Observation, f: int, method: str, where: str) -> Observation:
    gb = o.gbuffer
    if len(gb.shape) != 2:
        raise ValueError(
            f"{where}: downsampling needs an (H, W) image G-buffer, got sample shape {gb.shape}")
    h, w = gb.shape
    if h // f < 1 or w // f < 1:
        raise ValueError(f"factor: {f} is larger than the {h} x {w} image of {where}")
    valid = _informative(o)
    arrays = {"normal": gb.normal, "position": gb.position, "albedo": gb.albedo}
    arrays = {k: None if v is None else np.asarray(v, np.float64) for k, v in arrays.items()}
    target = np.asarray(o.target, np.float64)
    scale = np.asarray(o.scale, np.float64)
    if f == 1:
        out = dict(arrays, target=target, scale=scale, valid=valid, visibility=o.visibility)
    elif method == "nearest":
        pick = lambda x: None if x is None else x[f // 2::f, f // 2::f][:h // f, :w // f]
        out = {k: pick(v) for k, v in arrays.items()}
        out.update(target=pick(target), scale=pick(scale), valid=pick(valid),
                   visibility=_per_light(o.visibility, pick))
    else:
        mean = lambda x: None if x is None else _blocks(x, f).mean(axis=2)
        cvalid = _blocks(valid, f).all(axis=2)
        normal = mean(arrays["normal"])
        length = np.linalg.norm(normal, axis=-1, keepdims=True)
        cvalid &= length[..., 0] > 0
        normal = np.where(length > 0, normal / np.where(length > 0, length, 1.0), 0.0)
        out = {"normal": normal, "position": mean(arrays["position"]),
               "albedo": mean(arrays["albedo"]), "target": mean(target),
               # sqrt(mean(w)) with w = scale^2 inside the block
               "scale": np.sqrt(mean(scale * scale)), "valid": cvalid,
               # a block's shadows average to a soft V (the shadowed fraction of its pixels)
               "visibility": _per_light(o.visibility, mean)}
    if not np.any(out["valid"]):
        raise ValueError(
            f"factor: at {f} no coarse pixel of {where} is fully inside its mask; use a smaller "
            "factor")
    dtype = jnp.result_type(gb.normal)
    cast = lambda x: None if x is None else jnp.asarray(x, dtype)
    coarse_gb = dl.GBuffer(normal=cast(out["normal"]), position=cast(out["position"]),
                           albedo=cast(out["albedo"]), mask=out["valid"])
    return _rebuild(o, coarse_gb, out["target"], out["scale"], out["valid"], out["visibility"])


def downsample(observations, factor: int, *, method: str = "mean"):
    """Each observation at ``1 / factor`` of its resolution (module docstring).

    Args:
        observations: an :class:`Observation`, a ``(gbuffer, target)`` pair, or a sequence of
            them; G-buffers of sample shape ``(H, W)``.
        factor: integer ``f >= 1``; rows and columns beyond a multiple of ``f`` are dropped.
        method: ``"mean"`` (block averages; a coarse pixel needs all its fine pixels inside the
            mask) or ``"nearest"`` (the pixel ``(f // 2, f // 2)`` of each block).

    Returns:
        The same kind of container (one :class:`Observation`, or a tuple), ``(H // f, W // f)``.
    """
    f = _check_factor(factor)
    if method not in DOWNSAMPLE_METHODS:
        raise ValueError(f"method: expected one of {DOWNSAMPLE_METHODS}, got {method!r}")
    obs = _as_observations(observations)
    out = tuple(_downsample_one(o, f, method, f"observations[{i}]") for i, o in enumerate(obs))
    return _same_container(observations, out)


def _check_fraction(fraction, name: str) -> float:
    if isinstance(fraction, bool) or not isinstance(fraction, numbers.Real):
        raise TypeError(f"{name}: expected a number in (0, 1], got {fraction!r}")
    if not (0.0 < float(fraction) <= 1.0):  # also refuses NaN
        raise ValueError(f"{name}: expected a number in (0, 1], got {fraction!r}")
    return float(fraction)


def _check_seed(seed) -> None:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"seed: expected an integer, got {seed!r}")


def subsample(observations, fraction: float, *, seed: int = 0):
    """Keep a random ``fraction`` of each observation's informative pixels.

    Of the ``n`` pixels inside an observation's mask (with weight > 0), ``k = max(1,
    round(fraction * n))`` are drawn uniformly without replacement
    (``numpy.random.default_rng(seed)``, one stream across the observations) and become the
    new mask; weights and targets are kept. Every solver step then costs about ``fraction`` of
    the full one (``fitting.make_problem`` shades only the masked samples).

    Args:
        observations: an :class:`Observation`, a ``(gbuffer, target)`` pair, or a sequence.
        fraction: in ``(0, 1]``; 1 returns the observations unchanged.
        seed: the random seed (an integer).

    Returns:
        The same kind of container (one :class:`Observation`, or a tuple).
    """
    fraction = _check_fraction(fraction, "fraction")
    _check_seed(seed)
    obs = _as_observations(observations)
    if fraction == 1.0:
        return _same_container(observations, obs)
    rng = np.random.default_rng(int(seed))
    out = []
    for o in obs:
        valid = _informative(o)
        where = np.flatnonzero(valid)
        k = max(1, int(round(fraction * where.size)))
        keep = np.zeros(valid.size, bool)
        keep[rng.choice(where, size=k, replace=False)] = True
        out.append(_rebuild(o, o.gbuffer, o.target, o.scale, keep.reshape(valid.shape),
                            o.visibility))
    return _same_container(observations, tuple(out))


@dataclasses.dataclass(frozen=True)
class PyramidResult(FitResult):
    """What :func:`fit_pyramid` returns: the last level's :class:`FitResult` (its scene,
    parameters, standard errors, residual statistics), with the totals of all levels in
    ``steps``, ``wall_time`` (plus the seconds spent downsampling and subsampling) and
    ``compile_time``; ``initial`` is the first level's start. ``history`` concatenates the
    levels (times run on; each level's loss is its own sum over its own pixels, so it jumps at
    the level boundaries). ``levels``: each level's own result; ``factors``: their factors.
    """

    levels: tuple[FitResult, ...] = ()
    factors: tuple[int, ...] = ()


def _check_levels(levels) -> tuple[int, ...]:
    if isinstance(levels, numbers.Integral) or not isinstance(levels, Sequence) or not levels:
        raise ValueError(f"levels: expected a non-empty sequence of integers, got {levels!r}")
    out = []
    for f in levels:
        if isinstance(f, bool) or not isinstance(f, numbers.Integral) or f < 1:
            raise ValueError(f"levels: expected integers >= 1, got {levels!r}")
        out.append(int(f))
    if any(a <= b for a, b in zip(out, out[1:], strict=False)):
        raise ValueError(f"levels: expected strictly decreasing factors (coarse to fine), got "
                         f"{levels!r}")
    return tuple(out)


def _has_maps(scene: dl.Scene) -> bool:
    m = scene.material
    return any(x is not None and jnp.ndim(x) >= 2
               for x in (m.ka, m.kd, m.ks, m.shininess, m.emissive))


def fit_pyramid(scene: dl.Scene, observations, free: Callable, *,
                levels: Sequence[int] = (4, 2, 1), method: str = "mean",
                pixel_fraction: float = 1.0, seed: int = 0, **fit_kwargs) -> PyramidResult:
    """Coarse to fine: fit at ``1 / levels[0]`` resolution, then warm-start each finer level.

    Level ``k`` fits ``downsample(observations, levels[k], method=method)`` (then
    ``subsample(..., pixel_fraction, seed=seed)`` when ``pixel_fraction < 1``) with
    :func:`fitting.fit`, starting from the scene level ``k - 1`` fitted. ``levels=(4,)`` is a
    fixed quarter-resolution fit; ``levels=(1,), pixel_fraction=0.25`` a subsampled one.

    Args:
        scene, observations, free: as for :func:`fitting.fit`.
        levels: strictly decreasing integer factors, coarse to fine (default ``(4, 2, 1)``).
        method: :func:`downsample`'s ``"mean"`` or ``"nearest"``.
        pixel_fraction, seed: :func:`subsample` at every level.
        **fit_kwargs: passed to every level's :func:`fitting.fit` (``solver``, ``rtol``, ...).

    Returns:
        A :class:`PyramidResult`.
    """
    factors = _check_levels(levels)
    if method not in DOWNSAMPLE_METHODS:
        raise ValueError(f"method: expected one of {DOWNSAMPLE_METHODS}, got {method!r}")
    if not isinstance(scene, dl.Scene):
        raise TypeError(f"scene: expected a difflight.Scene, got {type(scene).__name__}")
    if factors != (1,) and _has_maps(scene):
        raise ValueError("scene: per-pixel material maps cannot follow the image to a coarser "
                         "level; use levels=(1,) (subsampling keeps them aligned)")
    for key in ("observations", "free", "scene"):
        if key in fit_kwargs:
            raise TypeError(f"fit_pyramid: {key} given twice")
    pixel_fraction = _check_fraction(pixel_fraction, "pixel_fraction")
    _check_seed(seed)
    results: list[FitResult] = []
    prep = 0.0
    current = scene
    for f in factors:
        t0 = time.perf_counter()
        level = downsample(observations, f, method=method) if f > 1 else observations
        if pixel_fraction != 1.0:
            level = subsample(level, pixel_fraction, seed=seed)
        prep += time.perf_counter() - t0
        result = fit(current, level, free, **fit_kwargs)
        results.append(result)
        current = result.scene
    last = results[-1]
    offsets = np.cumsum([0.0] + [r.wall_time for r in results[:-1]])
    history = History(
        loss=np.concatenate([r.history.loss for r in results]),
        time=np.concatenate([r.history.time + off for r, off in zip(results, offsets,
                                                                     strict=True)]))
    fields = {f.name: getattr(last, f.name) for f in dataclasses.fields(FitResult)}
    fields.update(initial=results[0].initial, steps=sum(r.steps for r in results),
                  wall_time=sum(r.wall_time for r in results) + prep,
                  compile_time=sum(r.compile_time for r in results), history=history)
    return PyramidResult(**fields, levels=tuple(results), factors=factors)
