"""A pinhole camera with intrinsics: the rigid view (:class:`Camera`) plus the projection.

Conventions
    View space is :class:`Camera`'s (and OpenGL's): eye at the origin, x right, y up, looking
    down -z. Pixel ``(i, j)`` is row ``i`` from the top, column ``j`` from the left; its centre is
    at pixel coordinates ``(x, y) = (j + 0.5, i + 0.5)`` (x right, y *down*, the origin at the
    image's top-left corner, as in OpenCV and Blender's renders). A pixel's ray passes through its
    centre: view-space direction ``((x - cx) / fx, -(y - cy) / fy, -1)`` with ``fx, fy, cx, cy``
    from the intrinsic matrix ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (OpenCV's K, skew
    ``s`` allowed). So ``fov_y`` gives ``fy = fx = (height / 2) / tan(fov_y / 2)`` and the
    principal point at the image centre, the same rays as :func:`difflight.scenes.camera_rays`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._camera import Camera
from ._checks import as_float, as_matrix, is_concrete

__all__ = ["PerspectiveCamera", "SENSOR_FITS"]

SENSOR_FITS = ("AUTO", "HORIZONTAL", "VERTICAL")


def _size(x, name: str) -> int:
    if isinstance(x, bool) or not isinstance(x, int | np.integer) or x < 1:
        raise ValueError(f"PerspectiveCamera.{name}: expected an int >= 1, got {x!r}")
    return int(x)


def _positive(x, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name}: expected a number, got {type(x).__name__}") from err
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: must be finite and > 0, got {x!r}")
    return v


class PerspectiveCamera(eqx.Module):
    """A pinhole camera: ``view`` (world to view, rigid), the image size and the intrinsics.

    Args:
        view: a :class:`Camera` (e.g. :func:`difflight.look_at`).
        width, height: the image size in pixels.
        fov_y: the vertical field of view in radians, in (0, pi). Square pixels, the principal
            point at the image centre. Use :meth:`from_intrinsics` or :meth:`from_blender` for
            anything else.

    ``K`` (3, 3) is a differentiable leaf; the module docstring gives the pixel convention.
    """

    view: Camera
    K: Float[Array, "3 3"]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def __init__(self, view, width, height, fov_y=None, *, K=None):
        if not isinstance(view, Camera):
            raise TypeError(
                f"PerspectiveCamera.view: expected a difflight.Camera (e.g. dl.look_at(...)), "
                f"got {type(view).__name__}")
        self.width, self.height = _size(width, "width"), _size(height, "height")
        if (fov_y is None) == (K is None):
            raise ValueError("PerspectiveCamera: give exactly one of fov_y and K")
        if K is None:
            fov = as_float(fov_y, "PerspectiveCamera.fov_y")
            if fov.ndim != 0:
                raise ValueError(f"PerspectiveCamera.fov_y: expected a scalar, got {fov.shape}")
            if is_concrete(fov) and not 0 < float(fov) < np.pi:
                raise ValueError(
                    f"PerspectiveCamera.fov_y: expected an angle in (0, pi) radians, got "
                    f"{float(fov)!r}")
            f = (self.height / 2) / jnp.tan(fov / 2)
            zero, one = jnp.zeros_like(f), jnp.ones_like(f)
            K = jnp.stack([jnp.stack([f, zero, zero + self.width / 2]),
                           jnp.stack([zero, f, zero + self.height / 2]),
                           jnp.stack([zero, zero, one])])
        self.view = view
        self.K = _check_K(K)

    @classmethod
    def from_intrinsics(cls, view, K, width, height) -> PerspectiveCamera:
        """A camera from OpenCV's 3x3 intrinsic matrix ``K`` (pixels; y down; module doc)."""
        return cls(view, width, height, K=K)

    @classmethod
    def from_blender(cls, view, *, lens=50.0, sensor_width=36.0, sensor_height=24.0,
                     sensor_fit="AUTO", shift_x=0.0, shift_y=0.0, width, height
                     ) -> PerspectiveCamera:
        """A camera from Blender's settings, by their Blender names (``Camera`` data block).

        ``lens`` (focal length, mm), ``sensor_width``/``sensor_height`` (mm), ``sensor_fit``
        (``"AUTO"``: ``sensor_width`` spans the larger image side; ``"HORIZONTAL"``:
        ``sensor_width`` spans the width; ``"VERTICAL"``: ``sensor_height`` spans the height),
        ``shift_x``/``shift_y`` (in units of the fitted side, as Blender's), and the render's
        ``width``/``height`` (resolution times percentage; square pixels assumed). ``view`` is
        the inverse of the camera object's ``matrix_world`` (without scale): Blender cameras look
        down their local -z with y up, which is this view space. The focal length in pixels is
        ``fitted side * lens / sensor size``; the shift moves the principal point to
        ``(width / 2 - shift_x * side, height / 2 + shift_y * side)``.
        """
        width, height = _size(width, "width"), _size(height, "height")
        lens = _positive(lens, "from_blender.lens")
        if sensor_fit not in SENSOR_FITS:
            raise ValueError(
                f"from_blender.sensor_fit: expected one of {SENSOR_FITS}, got {sensor_fit!r}")
        if sensor_fit == "VERTICAL":
            sensor, side = _positive(sensor_height, "from_blender.sensor_height"), height
        else:
            sensor = _positive(sensor_width, "from_blender.sensor_width")
            side = width if sensor_fit == "HORIZONTAL" or width >= height else height
        f = side * lens / sensor
        cx = width / 2 - float(shift_x) * side
        cy = height / 2 + float(shift_y) * side
        K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        return cls(view, width, height, K=K)

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width)."""
        return (self.height, self.width)

    def ray_planes(self) -> tuple[Array, Array]:
        """The view-space ray through each pixel centre as two planes ``(x, y)``, broadcastable
        to (H, W): the direction is ``(x, y, -1)`` (``y`` is (H, 1); ``x`` is (1, W), or
        (H, W) with skew). Cheaper than :meth:`rays` when used in arithmetic."""
        dtype = self.K.dtype
        x = jnp.arange(self.width, dtype=dtype) + 0.5
        y = jnp.arange(self.height, dtype=dtype) + 0.5
        fx, s, cx = self.K[0, 0], self.K[0, 1], self.K[0, 2]
        fy, cy = self.K[1, 1], self.K[1, 2]
        yc = (y[:, None] - cy) / fy
        xc = (x[None, :] - cx - s * yc) / fx
        return xc, -yc

    def rays(self) -> Float[Array, "H W 3"]:
        """View-space ray directions (H, W, 3) through the pixel centres, with ``z = -1`` (not
        unit length: ``t * ray`` is the point at depth ``t``)."""
        x, y = self.ray_planes()
        x, y = jnp.broadcast_arrays(x, y)
        return jnp.stack([x, y, -jnp.ones_like(x)], axis=-1)


def _check_K(K) -> Array:
    k = as_matrix(K, "PerspectiveCamera.K", (3, 3))
    if is_concrete(k):
        a = np.asarray(k, np.float64)
        if not (a[0, 0] > 0 and a[1, 1] > 0):
            raise ValueError(
                "PerspectiveCamera.K: focal lengths K[0, 0] and K[1, 1] must be > 0 (a zero "
                f"field of view has none), got {float(a[0, 0]):g}, {float(a[1, 1]):g}")
        if not np.allclose(a[1, 0], 0) or not np.allclose(a[2], [0, 0, 1]):
            raise ValueError(
                "PerspectiveCamera.K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got "
                f"{a.tolist()}")
    return k
