"""Free parameters: which scene leaves are fitted, and the maps to and from the solver's space.

The solver sees one flat vector ``u`` of unconstrained reals. Each free leaf of the scene (an
array such as ``material.kd`` or ``lights[0].position``) owns a segment of ``u`` and a
*constraint*: a smooth bijection from the reals onto the leaf's allowed set, with an exact
inverse so that the initial scene maps to ``u0`` and back.

Default constraints, keyed by the leaf's field name (override with ``constraints=``):

============================================  ================================================
field                                         natural value ``x`` from unconstrained ``u``
============================================  ================================================
``ambient``, ``diffuse``, ``specular``,       ``x = softplus(u) = log(1 + e^u)``  (``x > 0``)
``global_ambient``, ``ka``, ``kd``, ``ks``,
``emissive``, ``attenuation``, ``falloff``,
fog ``color``
``shininess``                                 ``x = 1 + softplus(u)``  (``x > 1``)
``position``                                  ``x = u`` (identity)
``direction``                                 a unit vector, ``u`` in R^2 per light: the
                                              stereographic chart around the initial
                                              direction ``d0`` (covers the sphere but ``-d0``)
spot ``inner_angle`` / ``outer_angle``        ``outer = pi/2 sigmoid(b)``,
                                              ``inner = outer sigmoid(a)``: ``0 < inner <
                                              outer < pi/2``; with one of them fixed,
                                              ``inner = outer sigmoid(a)`` or
                                              ``outer = inner + (pi/2 - inner) sigmoid(b)``
fog ``near`` / ``far``                        ``near = a``, ``far = near + softplus(b)``;
                                              with one fixed, ``far = near + softplus(b)`` or
                                              ``near = far - softplus(a)``
fog ``density``, light ``range``              ``x = softplus(u)``  (``x > 0``)
============================================  ================================================

Under ``Scene(convention="opengl")`` (OpenGL 2.1's ranges): ``falloff`` (``GL_SPOT_EXPONENT``)
``x = 128 sigmoid(u)`` in (0, 128); ``shininess`` ``x = 1 + 127 sigmoid(u)`` in (1, 128);
``outer_angle`` (``GL_SPOT_CUTOFF``) ``x = pi/2 sigmoid(u)`` in (0, pi/2), on its own (the
``inner_angle`` is 0 there and cannot be fitted).

Every default keeps a fitted value inside what :class:`difflight.Material`, the lights and
:func:`difflight.io.read_scene` accept, so a fit's output is always a valid scene. The
coefficients ``ka``, ``kd``, ``ks`` are kept ``>= 0``, not in ``[0, 1]``: they multiply light
intensities in the user's units (a Blender point light of P watts is ``P / (4 pi^2)``), so only
their products with the intensities are physical and an upper bound of 1 would bias a fit whose
intensities are fixed too low; ``constraints={"material.kd": "unit_interval"}`` gives
``x = sigmoid(u)`` in (0, 1) where that bound is wanted.

The sets are open: an initial value on the boundary (an intensity of exactly 0, an inner angle
of 0) has no finite preimage and is refused with a ``ValueError`` naming the leaf; start inside
or pass ``constraints={"name": "none"}``. Fitted directions come back unit length.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, Float

__all__ = [
    "AbstractConstraint",
    "Identity",
    "Positive",
    "AtMost",
    "Interval",
    "from_bounds",
    "CONSTRAINT_NAMES",
    "FreeLeaf",
    "select_free",
    "build_blocks",
]

HALF_PI = math.pi / 2


# ---------------------------------------------------------------------------------------------
# Elementwise constraints (public)
# ---------------------------------------------------------------------------------------------


def _softplus_inverse(y):
    """``u`` with ``softplus(u) = y`` for ``y > 0``: ``u = y + log(1 - e^-y)`` (stable)."""
    return y + jnp.log(-jnp.expm1(-y))


def _logit(p):
    return jnp.log(p) - jnp.log1p(-p)


class AbstractConstraint(eqx.Module):
    """An elementwise bijection ``forward: R -> S`` onto an open set ``S``, with its inverse."""

    @abc.abstractmethod
    def forward(self, u: Array) -> Array:
        """Natural value from the unconstrained one."""

    @abc.abstractmethod
    def inverse(self, x: Array) -> Array:
        """Unconstrained value from the natural one (``x`` must lie in the open set)."""

    @abc.abstractmethod
    def contains(self, x: np.ndarray) -> np.ndarray:
        """Boolean mask: which entries lie strictly inside the set."""

    @abc.abstractmethod
    def describe(self) -> str:
        """A short human-readable statement of the set, e.g. ``"> 0 (softplus)"``."""


class Identity(AbstractConstraint):
    """No constraint: ``x = u``."""

    def forward(self, u):
        return u

    def inverse(self, x):
        return x

    def contains(self, x):
        return np.isfinite(x)

    def describe(self):
        return "unconstrained"


class Positive(AbstractConstraint):
    """``x = lower + softplus(u)``: ``x > lower`` (``lower = 0`` for intensities, 1 for ``ns``)."""

    lower: float = eqx.field(static=True, default=0.0)

    def forward(self, u):
        return self.lower + jax.nn.softplus(u)

    def inverse(self, x):
        return _softplus_inverse(x - self.lower)

    def contains(self, x):
        return np.isfinite(x) & (x > self.lower)

    def describe(self):
        return f"> {self.lower:g} (softplus)"


class AtMost(AbstractConstraint):
    """``x = upper - softplus(u)``: ``x < upper``."""

    upper: float = eqx.field(static=True, default=0.0)

    def forward(self, u):
        return self.upper - jax.nn.softplus(u)

    def inverse(self, x):
        return _softplus_inverse(self.upper - x)

    def contains(self, x):
        return np.isfinite(x) & (x < self.upper)

    def describe(self):
        return f"< {self.upper:g} (softplus)"


class Interval(AbstractConstraint):
    """``x = lower + (upper - lower) sigmoid(u)``: ``lower < x < upper``."""

    lower: float = eqx.field(static=True, default=0.0)
    upper: float = eqx.field(static=True, default=1.0)

    def __check_init__(self):
        if not self.upper > self.lower:
            raise ValueError(
                f"Interval: upper must be > lower, got lower={self.lower}, upper={self.upper}")

    def forward(self, u):
        return self.lower + (self.upper - self.lower) * jax.nn.sigmoid(u)

    def inverse(self, x):
        return _logit((x - self.lower) / (self.upper - self.lower))

    def contains(self, x):
        return np.isfinite(x) & (x > self.lower) & (x < self.upper)

    def describe(self):
        return f"in ({self.lower:g}, {self.upper:g}) (sigmoid)"


def from_bounds(lower=None, upper=None) -> AbstractConstraint:
    """The constraint for ``lower < x < upper`` (either bound optional; scalars)."""
    lo = None if lower is None else float(lower)
    hi = None if upper is None else float(upper)
    if lo is not None and hi is not None:
        return Interval(lo, hi)
    if lo is not None:
        return Positive(lo)
    if hi is not None:
        return AtMost(hi)
    return Identity()


# Joint constraints are chosen by name only; they are not elementwise.
_UNIT_VECTOR = "unit_vector"
_CONE = "cone"
_FOG_RANGE = "fog_range"

CONSTRAINT_NAMES: dict[str, Any] = {
    "none": Identity(),
    "identity": Identity(),
    "positive": Positive(),
    "at_least_one": Positive(1.0),
    "unit_interval": Interval(0.0, 1.0),
    _UNIT_VECTOR: _UNIT_VECTOR,
    _CONE: _CONE,
    _FOG_RANGE: _FOG_RANGE,
}

_DEFAULTS: dict[str, Any] = {
    "ambient": Positive(),
    "diffuse": Positive(),
    "specular": Positive(),
    "global_ambient": Positive(),
    "ks": Positive(),
    "emissive": Positive(),
    "attenuation": Positive(),
    "falloff": Positive(),
    "shininess": Positive(1.0),
    "ka": Positive(),
    "kd": Positive(),
    "position": Identity(),
    "color": Positive(),
    "direction": _UNIT_VECTOR,
    "inner_angle": _CONE,
    "outer_angle": _CONE,
    "near": _FOG_RANGE,
    "far": _FOG_RANGE,
    "density": Positive(),
    "range": Positive(),
}

# Under Scene(convention="opengl") (OpenGL 2.1, Table 2.10): GL_SPOT_EXPONENT and GL_SHININESS
# in [0, 128], GL_SPOT_CUTOFF (outer_angle; inner_angle is 0 there) in (0, pi/2].
_OPENGL_DEFAULTS: dict[str, Any] = {
    "falloff": Interval(0.0, 128.0),
    "shininess": Interval(1.0, 128.0),
    "outer_angle": Interval(0.0, HALF_PI),
}


# ---------------------------------------------------------------------------------------------
# Selecting the free leaves
# ---------------------------------------------------------------------------------------------


class _Marker:
    """Stands in for scene leaf number ``index`` while ``free`` is called."""

    __slots__ = ("index",)

    def __init__(self, index: int):
        self.index = index

    def __repr__(self):
        return f"<leaf {self.index}>"


@dataclass(frozen=True)
class FreeLeaf:
    """One free leaf: its index among the scene's leaves, its path and field name, its shape."""

    index: int
    path: tuple  # jax key path
    name: str  # "lights[0].position"
    field: str  # "position"
    parent: tuple  # key path of the module holding it (groups spot angles, fog near/far)
    shape: tuple[int, ...]


def path_name(path, roots: tuple[str, ...] | None = None) -> str:
    """A leaf's key path in words, ``"lights[0].position"``. With ``roots`` the path starts in
    a tuple whose entries are named by them: ``roots=("scene", "gbuffer")`` gives
    ``"scene.material.kd"`` for ``(SequenceKey(0), GetAttrKey("material"), ...)``."""
    path = tuple(path)
    if roots is not None and path and isinstance(path[0], jtu.SequenceKey):
        return roots[path[0].idx] + jtu.keystr(path[1:])
    return jtu.keystr(path).lstrip(".")



def _field_name(path) -> str:
    for key in reversed(path):
        if isinstance(key, jtu.GetAttrKey):
            return key.name
    return path_name(path)


def _picked_markers(obj, picked) -> list[_Marker]:
    leaves = jtu.tree_leaves(picked, is_leaf=lambda x: x is None or isinstance(x, _Marker))
    out = []
    for leaf in leaves:
        if leaf is None:
            raise ValueError(
                f"{obj}: selected a field that is None (e.g. a light without attenuation, a "
                "scene without fog, or kd=None); give it a value to fit it")
        if not isinstance(leaf, _Marker):
            raise TypeError(
                f"{obj}: must return fields of the scene, e.g. lambda s: (s.material.kd, "
                f"s.lights[0].position); got a {type(leaf).__name__}")
        out.append(leaf)
    return out


def marked_scene(scene):
    """The scene with every leaf replaced by a marker, and its (path, leaf) list and treedef."""
    with_path, treedef = jtu.tree_flatten_with_path(scene)
    marked = jtu.tree_unflatten(treedef, [_Marker(i) for i in range(len(with_path))])
    return marked, with_path, treedef


def resolve_path(scene, where: Callable, what: str) -> list[int]:
    """Leaf indices selected by ``where(scene)`` (a function in the ``eqx.tree_at`` idiom)."""
    marked, _, _ = marked_scene(scene)
    try:
        picked = where(marked)
    except Exception as err:  # indexing into a leaf, a typo in a field name, ...
        raise TypeError(
            f"{what}: must only select fields of the scene, e.g. lambda s: (s.material.kd, "
            f"s.lights[0].position); calling it raised {type(err).__name__}: {err}") from err
    return [m.index for m in _picked_markers(what, picked)]


def select_free(scene, free: Callable) -> tuple[list[FreeLeaf], Any, list, Any]:
    """Resolve ``free(scene)`` to leaves.

    Returns ``(leaves, out_template, scene_leaves, treedef)`` where ``out_template`` is the
    pytree ``free`` returned with each selected leaf replaced by its position in ``leaves``
    (used to give standard errors the same structure as ``free(scene)``).
    """
    if not callable(free):
        raise TypeError(
            "free: expected a function selecting fields, e.g. lambda s: (s.material.kd, "
            f"s.lights[0].position), got {type(free).__name__}")
    marked, with_path, treedef = marked_scene(scene)
    try:
        picked = free(marked)
    except Exception as err:
        raise TypeError(
            "free: must only select fields of the scene, e.g. lambda s: (s.material.kd, "
            f"s.lights[0].position); calling it raised {type(err).__name__}: {err}") from err
    markers = _picked_markers("free", picked)
    if not markers:
        raise ValueError("free: selected no parameters")
    seen: dict[int, int] = {}
    leaves: list[FreeLeaf] = []
    for m in markers:
        path, value = with_path[m.index]
        if m.index in seen:
            raise ValueError(f"free: selects {path_name(path)} twice")
        if not (hasattr(value, "dtype") and jnp.issubdtype(value.dtype, jnp.floating)):
            raise TypeError(f"free: {path_name(path)} is not a floating-point array")
        seen[m.index] = len(leaves)
        leaves.append(FreeLeaf(index=m.index, path=tuple(path), name=path_name(path),
                               field=_field_name(path), parent=tuple(path[:-1]),
                               shape=tuple(np.shape(value))))
    template = jtu.tree_map(lambda m: seen[m.index], picked,
                            is_leaf=lambda x: isinstance(x, _Marker))
    return leaves, template, [v for _, v in with_path], treedef


# ---------------------------------------------------------------------------------------------
# Constraint resolution
# ---------------------------------------------------------------------------------------------


def _as_constraint(value, key) -> Any:
    if isinstance(value, AbstractConstraint):
        return value
    if isinstance(value, str):
        if value not in CONSTRAINT_NAMES:
            raise ValueError(
                f"constraints[{key!r}]: unknown constraint {value!r}; expected one of "
                f"{sorted(CONSTRAINT_NAMES)} or a fitting.AbstractConstraint")
        return CONSTRAINT_NAMES[value]
    if value is None:
        return Identity()
    raise TypeError(
        f"constraints[{key!r}]: expected a constraint name or a fitting.AbstractConstraint, got "
        f"{type(value).__name__}")


def resolve_constraints(scene, leaves: list[FreeLeaf], constraints) -> list[Any]:
    """The constraint of each free leaf: by path, then by field name, then the default."""
    by_index: dict[int, Any] = {}
    by_field: dict[str, Any] = {}
    if constraints is None:
        constraints = {}
    if isinstance(constraints, Mapping):
        items = list(constraints.items())
    elif isinstance(constraints, Sequence) and not isinstance(constraints, str):
        items = list(constraints)
    else:
        raise TypeError(
            "constraints: expected a dict {field name | path | function: constraint}, got "
            f"{type(constraints).__name__}")
    names = {leaf.name: leaf.index for leaf in leaves}
    fields = {leaf.field for leaf in leaves}
    for item in items:
        try:
            key, value = item
        except (TypeError, ValueError) as err:
            raise TypeError(f"constraints: expected (key, constraint) pairs, got {item!r}") from err
        c = _as_constraint(value, key)
        if callable(key):
            for idx in resolve_path(scene, key, f"constraints key {key!r}"):
                by_index[idx] = c
        elif isinstance(key, str) and key in names:
            by_index[names[key]] = c
        elif isinstance(key, str) and key in fields:
            by_field[key] = c
        elif isinstance(key, str):
            raise ValueError(
                f"constraints: {key!r} names no free parameter; free parameters are "
                f"{sorted(names)} (fields {sorted(fields)})")
        else:
            raise TypeError(f"constraints: keys must be names or functions, got {key!r}")
    defaults = _DEFAULTS
    if getattr(scene, "convention", "lecture") == "opengl":
        defaults = _DEFAULTS | _OPENGL_DEFAULTS
        for leaf in leaves:
            if leaf.field == "inner_angle" and leaf.index not in by_index \
                    and leaf.field not in by_field:
                raise ValueError(
                    f"{leaf.name}: a spot light's inner_angle is 0 under convention='opengl' "
                    "(GL_SPOT_CUTOFF is outer_angle): it cannot be fitted")
    out = []
    for leaf in leaves:
        if leaf.index in by_index:
            out.append(by_index[leaf.index])
        elif leaf.field in by_field:
            out.append(by_field[leaf.field])
        else:
            out.append(defaults.get(leaf.field, Identity()))
    return out


# ---------------------------------------------------------------------------------------------
# Blocks: the unconstrained <-> natural maps of one leaf or one coupled group of leaves
# ---------------------------------------------------------------------------------------------


def _sigmoid(u):
    return jax.nn.sigmoid(u)


class _Block(eqx.Module):
    """Maps a segment of ``u`` to the natural values of one or more free leaves (by position)."""

    members: tuple[int, ...] = eqx.field(static=True)  # positions in the list of free leaves

    @property
    @abc.abstractmethod
    def size(self) -> int:
        """Number of unconstrained scalars."""

    @abc.abstractmethod
    def forward(self, u: Float[Array, " k"]) -> tuple[Array, ...]:
        """Natural values of the member leaves from this block's segment of ``u``."""

    @abc.abstractmethod
    def inverse(self, values: Sequence[Array]) -> Float[Array, " k"]:
        """This block's segment of ``u`` from the members' natural values."""

    @abc.abstractmethod
    def describe(self) -> str:
        """The constraint in words."""


class _Elementwise(_Block):
    shape: tuple[int, ...] = eqx.field(static=True)
    constraint: AbstractConstraint

    @property
    def size(self):
        return int(np.prod(self.shape, dtype=int))

    def forward(self, u):
        return (self.constraint.forward(u.reshape(self.shape)),)

    def inverse(self, values):
        return jnp.ravel(self.constraint.inverse(jnp.asarray(values[0])))

    def describe(self):
        return self.constraint.describe()


def _tangent_basis(d0: np.ndarray) -> np.ndarray:
    """(N, 3, 3): rows e1, e2, d0 of a right-handed orthonormal frame per unit vector d0."""
    frames = []
    for d in d0:
        helper = np.eye(3)[int(np.argmin(np.abs(d)))]
        e1 = np.cross(d, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        frames.append(np.stack([e1, e2, d]))
    return np.stack(frames)


class _Direction(_Block):
    """Unit vectors, two unconstrained numbers each: the inverse stereographic projection
    ``d = (2 p1 e1 + 2 p2 e2 + (1 - |p|^2) d0) / (1 + |p|^2)`` around the initial ``d0``
    (``p = 0`` is ``d0``; every unit vector but ``-d0`` is reached, smoothly and one-to-one)."""

    count: int = eqx.field(static=True)
    frame: Float[Array, "n 3 3"]

    @property
    def size(self):
        return 2 * self.count

    def forward(self, u):
        p = u.reshape(self.count, 2)
        q = jnp.sum(p * p, axis=-1, keepdims=True)
        local = jnp.concatenate([2 * p, 1 - q], axis=-1) / (1 + q)
        return (jnp.einsum("nk,nkj->nj", local, self.frame),)

    def inverse(self, values):
        d = jnp.asarray(values[0])
        d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        local = jnp.einsum("nkj,nj->nk", self.frame, d)
        return jnp.ravel(local[:, :2] / (1 + local[:, 2:3]))

    def describe(self):
        return "unit vector (stereographic chart)"


class _Cone(_Block):
    """Spot half-angles with ``0 < inner < outer < pi/2`` (see the module docstring)."""

    has_inner: bool = eqx.field(static=True)
    has_outer: bool = eqx.field(static=True)
    count: int = eqx.field(static=True)
    fixed_inner: Array | None
    fixed_outer: Array | None

    @property
    def size(self):
        return self.count * (int(self.has_inner) + int(self.has_outer))

    def forward(self, u):
        n = self.count
        if self.has_inner and self.has_outer:
            a, b = u[:n], u[n:]
            outer = HALF_PI * _sigmoid(b)
            return outer * _sigmoid(a), outer
        if self.has_inner:
            return (self.fixed_outer * _sigmoid(u),)
        inner = self.fixed_inner
        return (inner + (HALF_PI - inner) * _sigmoid(u),)

    def inverse(self, values):
        if self.has_inner and self.has_outer:
            inner, outer = (jnp.asarray(v) for v in values)
            return jnp.concatenate([_logit(inner / outer), _logit(outer / HALF_PI)])
        if self.has_inner:
            return _logit(jnp.asarray(values[0]) / self.fixed_outer)
        inner = self.fixed_inner
        return _logit((jnp.asarray(values[0]) - inner) / (HALF_PI - inner))

    def describe(self):
        return "0 < inner_angle < outer_angle < pi/2"


class _FogRange(_Block):
    """Fog distances with ``far > near``."""

    has_near: bool = eqx.field(static=True)
    has_far: bool = eqx.field(static=True)
    fixed_near: Array | None
    fixed_far: Array | None

    @property
    def size(self):
        return int(self.has_near) + int(self.has_far)

    def forward(self, u):
        if self.has_near and self.has_far:
            return u[0], u[0] + jax.nn.softplus(u[1])
        if self.has_near:
            return (self.fixed_far - jax.nn.softplus(u[0]),)
        return (self.fixed_near + jax.nn.softplus(u[0]),)

    def inverse(self, values):
        if self.has_near and self.has_far:
            near, far = (jnp.asarray(v) for v in values)
            return jnp.stack([near, _softplus_inverse(far - near)])
        if self.has_near:
            return jnp.reshape(_softplus_inverse(self.fixed_far - jnp.asarray(values[0])), (1,))
        return jnp.reshape(_softplus_inverse(jnp.asarray(values[0]) - self.fixed_near), (1,))

    def describe(self):
        return "far > near"


def _value_error_outside(leaf: FreeLeaf, value, what: str):
    raise ValueError(
        f"{leaf.name}: initial value {np.asarray(value).tolist()} is not strictly inside its "
        f"constraint ({what}); start inside the set or override it, e.g. "
        f"constraints={{{leaf.name!r}: 'none'}}")


def build_blocks(leaves: list[FreeLeaf], constraints: list[Any], scene_leaves: list,
                 with_index: dict[tuple, int]) -> tuple[_Block, ...]:
    """Group the free leaves into blocks and check the initial values lie inside the sets.

    ``with_index`` maps a leaf's key path to its index among ``scene_leaves`` (to find the
    fixed partner of a coupled leaf).
    """
    blocks: list[_Block] = []
    done: set[int] = set()
    position = {leaf.index: k for k, leaf in enumerate(leaves)}
    for k, (leaf, c) in enumerate(zip(leaves, constraints, strict=True)):
        if k in done:
            continue
        value = np.asarray(scene_leaves[leaf.index])
        if isinstance(c, AbstractConstraint):
            if not np.all(c.contains(value)):
                _value_error_outside(leaf, value, c.describe())
            blocks.append(_Elementwise(members=(k,), shape=leaf.shape, constraint=c))
        elif c == _UNIT_VECTOR:
            if value.ndim != 2 or value.shape[-1] != 3:
                raise ValueError(
                    f"{leaf.name}: 'unit_vector' needs shape (N, 3), got {value.shape}")
            norm = np.linalg.norm(value, axis=-1, keepdims=True)
            if not np.all(np.isfinite(value)) or np.any(norm == 0):
                _value_error_outside(leaf, value, "non-zero direction")
            frame = _tangent_basis(value / norm)
            blocks.append(_Direction(members=(k,), count=value.shape[0],
                                     frame=jnp.asarray(frame, dtype=value.dtype)))
        elif c == _CONE:
            if leaf.field not in ("inner_angle", "outer_angle"):
                raise ValueError(f"constraints: 'cone' applies to spot angles, not {leaf.name}")
            blocks.append(_cone_block(k, leaf, leaves, constraints, scene_leaves, with_index,
                                      position, done))
        elif c == _FOG_RANGE:
            if leaf.field not in ("near", "far"):
                raise ValueError(
                    f"constraints: 'fog_range' applies to fog near/far, not {leaf.name}")
            blocks.append(_fog_block(k, leaf, leaves, constraints, scene_leaves, with_index,
                                     position, done))
        else:  # pragma: no cover - resolve_constraints only produces the above
            raise TypeError(f"{leaf.name}: unknown constraint {c!r}")
        done.add(k)
    return tuple(blocks)


def _partner(leaf: FreeLeaf, field: str, leaves, constraints, scene_leaves, with_index, position,
             joint: str):
    """The sibling leaf ``field`` of ``leaf``: (its free position or None, its value)."""
    path = leaf.parent + (jtu.GetAttrKey(field),)
    idx = with_index[path]
    k = position.get(idx)
    if k is not None and constraints[k] != joint:
        raise ValueError(
            f"constraints: {leaf.name} and {leaves[k].name} are constrained together "
            f"({joint}); override both or neither")
    return k, np.asarray(scene_leaves[idx])


def _cone_block(k, leaf, leaves, constraints, scene_leaves, with_index, position, done):
    other = "outer_angle" if leaf.field == "inner_angle" else "inner_angle"
    k_other, v_other = _partner(leaf, other, leaves, constraints, scene_leaves, with_index,
                                position, _CONE)
    v_self = np.asarray(scene_leaves[leaf.index])
    inner, outer = (v_self, v_other) if leaf.field == "inner_angle" else (v_other, v_self)
    ok = np.all(np.isfinite(inner) & np.isfinite(outer) & (inner > 0) & (inner < outer)
                & (outer < HALF_PI))
    if not ok:
        raise ValueError(
            f"{leaf.parent and path_name(leaf.parent)}: initial spot angles inner_angle="
            f"{inner.tolist()}, outer_angle={outer.tolist()} must satisfy 0 < inner < outer < "
            "pi/2 for the 'cone' constraint; start inside or override both with 'none'")
    k_inner, k_outer = (k, k_other) if leaf.field == "inner_angle" else (k_other, k)
    members = tuple(x for x in (k_inner, k_outer) if x is not None)
    done.update(members)
    dtype = v_self.dtype
    return _Cone(
        members=members, has_inner=k_inner is not None, has_outer=k_outer is not None,
        count=int(v_self.size),
        fixed_inner=None if k_inner is not None else jnp.asarray(inner, dtype),
        fixed_outer=None if k_outer is not None else jnp.asarray(outer, dtype))


def _fog_block(k, leaf, leaves, constraints, scene_leaves, with_index, position, done):
    other = "far" if leaf.field == "near" else "near"
    k_other, v_other = _partner(leaf, other, leaves, constraints, scene_leaves, with_index,
                                position, _FOG_RANGE)
    v_self = np.asarray(scene_leaves[leaf.index])
    near, far = (v_self, v_other) if leaf.field == "near" else (v_other, v_self)
    if not (np.isfinite(near) and np.isfinite(far) and far > near):
        raise ValueError(
            f"fog: initial near={near.tolist()}, far={far.tolist()} must satisfy far > near")
    k_near, k_far = (k, k_other) if leaf.field == "near" else (k_other, k)
    members = tuple(x for x in (k_near, k_far) if x is not None)
    done.update(members)
    dtype = v_self.dtype
    return _FogRange(
        members=members, has_near=k_near is not None, has_far=k_far is not None,
        fixed_near=None if k_near is not None else jnp.asarray(near, dtype),
        fixed_far=None if k_far is not None else jnp.asarray(far, dtype))
