"""Mesh observations: fit materials and lights to an image of a rasterized mesh.

A :class:`MeshObservation` is an :class:`Observation` whose image comes from
:func:`difflight.shade_mesh` rather than from ``shade`` on a pixel G-buffer. Visibility and the
barycentrics are fixed when it is built (the mesh and camera are data, not unknowns), so:

* ``"phong"``: the observation *is* a G-buffer observation (the interpolated view-space
  G-buffer, interpolated once); every fitting path (compaction, Jacobian groups) applies.
* ``"gouraud"``: the equation runs on a (V,) G-buffer of the vertices; each pixel is the
  barycentric blend of its face's three vertex colours (a fixed (P, 3) gather and weights).
* ``"flat"``: the equation runs on an (F,) G-buffer of the face centroids; each pixel takes
  its face's colour.

A given or traced visibility lives on the same samples: (N_i, H, W) for Phong, (N_i, V) for
Gouraud, (N_i, F) for flat (``dl.visibility(..., shading=)``).

The scene's lights are in world space (the mesh's), as for ``shade_mesh``: each residual
evaluation moves them to view space with the camera (a rigid transform, differentiable).
Free per-vertex material arrays and texels (many unknowns, each pixel reading 3 vertices or 4
texels) are :func:`fitting.fit_mesh_maps`' job (a sparse Jacobian), and :func:`fitting.fit`
routes them there (``fitting/_mesh_route.py``): its dense Jacobian would be m x (3 V).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

import difflight as dl

from ._problem import Observation, padded_index

__all__ = ["MeshObservation"]


class MeshObservation(Observation):
    """One image of a mesh to fit, for :func:`fitting.fit` beside G-buffer observations.

    Args:
        mesh: the :class:`difflight.Mesh` (world space).
        fragments: ``dl.rasterize(mesh, camera)``, or ``None`` to rasterize here.
        camera: the :class:`difflight.PerspectiveCamera` the target was seen through.
        target: (H, W, 3) linear RGB.
        shading: the shading model, ``"phong"``, ``"gouraud"`` or ``"flat"`` (see
            :func:`difflight.shade_mesh`; not the specular model).
        mask, weight, lights: as for :class:`fitting.Observation` (default mask: the pixels
            that see the mesh).
        visibility: shadows held fixed, as :class:`fitting.Observation` takes them (one
            array or ``None`` per light module) at the samples the equation runs at:
            ``(N_i, H, W)`` per pixel for ``"phong"``, ``(N_i, V)`` per vertex for
            ``"gouraud"``, ``(N_i, F)`` per face for ``"flat"``; e.g. ``dl.visibility(mesh,
            scene, fragments, camera, shading=shading)``. :func:`fitting.fit` with
            ``shadows=mesh`` computes it, and recomputes it between solves as the lights move.

    ``mesh`` is kept (``MeshObservation.mesh``) so that :func:`fitting.fit` can hand free
    per-vertex arrays and texels to :func:`fitting.fit_mesh_maps` (its sparse Jacobian) when
    every observation shows the same mesh; :func:`fitting.make_problem` drops it (the residual
    never reads it). ``fit(..., jacobian="dense")`` keeps the dense m x 3V Jacobian instead
    (per-vertex arrays with ``"gouraud"`` only). ``K_d`` may come from the mesh's colours.
    """

    view: dl.Camera
    mesh: dl.Mesh | None
    corners: Int[Array, "*p k"] | None
    weights: Float[Array, "*p k"] | None
    hit: Bool[Array, "*p"] | None
    fragments: dl.Fragments
    camera: dl.PerspectiveCamera
    shading: str = eqx.field(static=True)

    def __init__(self, mesh, fragments, camera, target, *, shading="phong", mask=None,
                 weight=1.0, lights=None, visibility=None):
        if not isinstance(mesh, dl.Mesh):
            raise TypeError(f"MeshObservation.mesh: expected a difflight.Mesh, got "
                            f"{type(mesh).__name__}")
        if not isinstance(camera, dl.PerspectiveCamera):
            raise TypeError(f"MeshObservation.camera: expected a difflight.PerspectiveCamera, "
                            f"got {type(camera).__name__}")
        if shading not in dl.SHADING_MODELS:
            raise ValueError(f"MeshObservation.shading: expected one of {dl.SHADING_MODELS}, "
                             f"got {shading!r}")
        if fragments is None:
            fragments = dl.rasterize(mesh, camera)
        pixels = dl.interpolate(mesh, fragments, camera)
        super().__init__(pixels, target, mask=mask, weight=weight, lights=lights,
                         visibility=visibility if shading == "phong" else None)
        self.fragments = fragments
        self.camera = camera
        self.mesh = mesh
        self.view = camera.view
        self.shading = shading
        self.corners = self.weights = self.hit = None
        if shading == "phong":
            return
        face = np.maximum(np.asarray(fragments.face), 0)
        self.hit = jax.device_put(np.asarray(fragments.mask))
        if shading == "gouraud":
            self.gbuffer = dl.vertex_gbuffer(mesh, camera)
            self.corners = jax.device_put(mesh.faces[face])
            self.weights = dl.barycentrics(mesh, fragments, camera)
        else:
            self.gbuffer = dl.face_gbuffer(mesh, camera)
            self.corners = jax.device_put(face[..., None].astype(np.int32))
            self.weights = jnp.ones(face.shape + (1,), self.target.dtype)
        self.visibility = _samples_visibility(visibility, self.gbuffer.shape, shading)

    def render(self, scene: dl.Scene) -> Array:
        """``shade_mesh``'s image for ``scene`` (lights in world space), with the fixed
        visibility and barycentrics."""
        colours = dl.shade(self.view.transform(scene), self.gbuffer, self.eye,
                           visibility=self.visibility, nonfinite="mask")
        if self.shading == "phong":
            return colours
        image = jnp.sum(self.weights.astype(colours.dtype)[..., None] * colours[self.corners],
                        axis=-2)
        background = (jnp.zeros((), colours.dtype) if scene.fog is None
                      else jnp.asarray(scene.fog.color, colours.dtype))
        return jnp.where(self.hit[..., None], image, background)

    def compacted(self, buckets: bool = True) -> MeshObservation:
        """Only the pixels that carry information, padded to a bucket size with weight 0
        (see :meth:`Observation.compacted`)."""
        if self.shading == "phong":
            return super().compacted(buckets)
        keep = np.nonzero(np.any(np.asarray(self.scale) != 0, axis=-1).ravel())[0]
        index = padded_index(keep) if buckets else keep

        def take(x, zero_padding=False):
            a = np.asarray(x)
            a = a.reshape((-1,) + a.shape[len(self.hit.shape):])[index]
            if zero_padding:
                a[keep.size:] = 0
            return jax.device_put(a)

        return eqx.tree_at(
            lambda o: (o.target, o.scale, o.corners, o.weights, o.hit), self,
            (take(self.target, True), take(self.scale, True),
             *(take(getattr(self, n)) for n in ("corners", "weights", "hit"))))


def _samples_visibility(visibility, samples: tuple[int, ...], shading: str) -> tuple | None:
    """A Gouraud / flat visibility, one ``(N_i, V)`` / ``(N_i, F)`` array (or ``None``) per
    light module, on the device (the values are checked by ``make_problem``)."""
    if visibility is None:
        return None
    if not isinstance(visibility, tuple | list):
        raise TypeError("MeshObservation.visibility: expected a tuple with one array (or None) "
                        f"per light module, got {type(visibility).__name__}")
    visibility = tuple(None if v is None else jax.device_put(np.asarray(v)) for v in visibility)
    what = "vertex" if shading == "gouraud" else "face"
    for i, v in enumerate(visibility):
        if v is not None and tuple(v.shape[1:]) != samples:
            raise ValueError(f"MeshObservation.visibility[{i}]: expected shape (N, {samples[0]}) "
                             f"for shading={shading!r} (one value per light and {what}), got "
                             f"{tuple(v.shape)}")
    return visibility
