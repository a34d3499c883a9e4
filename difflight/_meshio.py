"""Mesh files through ``trimesh``: OBJ (+ MTL and texture), PLY, STL, glTF / GLB.

Re-exported by :mod:`difflight.io` as ``read_mesh``, ``write_mesh`` and ``MeshFileError``.

Coordinates are kept exactly as the file has them (no axis swap, no unit change); objects are
placed by the file's node transforms (glTF's scene graph) and concatenated into one mesh. Axis
conventions differ by format and tool, and are the user's to match with the camera:

* glTF / GLB: +Y up, -Z forward, metres, by the glTF specification. Blender's glTF exporter
  converts its Z-up world to this by default ("+Y Up"): ``(x, y, z)_blender -> (x, z, -y)``.
  A Blender camera's ``matrix_world`` must then get the same conversion, ``C @ matrix_world``
  with ``C = [[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]]``, or export without
  "+Y Up" so the file stays in Blender's coordinates.
* OBJ, PLY, STL: no convention in the format; Blender's OBJ exporter writes Y-up (forward -Z)
  by default, its PLY and STL exporters Z-up (Blender's own axes).

uv: the loaded mesh's uv have their origin at the texture's lower-left corner (trimesh flips
glTF's upper-left origin), as :class:`difflight.Texture` samples them. Vertex colours are read
as linear values ``c / 255`` (glTF's COLOR_0 is linear; PLY and OBJ have no colour space).
A base-colour texture image is sRGB-encoded (glTF and common practice) and is decoded to linear.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._mesh import Mesh, Texture

__all__ = ["read_mesh", "write_mesh", "MeshFileError", "MESH_FORMATS"]

MESH_FORMATS = (".obj", ".ply", ".stl", ".glb", ".gltf")


class MeshFileError(ValueError):
    """A file that is not a readable triangle mesh (names the file and the problem)."""


def _trimesh():
    try:
        import trimesh
    except ImportError as err:  # pragma: no cover - trimesh is a dependency
        raise ImportError("difflight.io.read_mesh needs trimesh (pip install trimesh)") from err
    return trimesh


def _suffix(path: Path, what: str) -> str:
    suffix = path.suffix.lower()
    if suffix not in MESH_FORMATS:
        raise MeshFileError(f"{path}: {what} supports {', '.join(MESH_FORMATS)}, not "
                            f"{suffix or 'a file without an extension'}")
    return suffix


def _file_normals(geometry) -> np.ndarray | None:
    # trimesh keeps normals read from the file in its cache and computes them (angle-weighted)
    # on demand otherwise: only the former are the file's.
    cache = getattr(getattr(geometry, "_cache", None), "cache", {})
    normals = cache.get("vertex_normals")
    return None if normals is None else np.asarray(normals, np.float64)


def _texture_image(visual) -> np.ndarray | None:
    material = getattr(visual, "material", None)
    image = getattr(material, "baseColorTexture", None)
    if image is None:
        image = getattr(material, "image", None)
    if image is None:
        return None
    from ._files import srgb_decode

    return srgb_decode(np.asarray(image.convert("RGB"), np.float64) / 255.0)


def _parts(scene, path: Path) -> list[dict]:
    """Each mesh instance of the scene, placed by its node transform, as arrays."""
    trimesh = _trimesh()
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        g = scene.geometry[name]
        if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
            continue
        m = np.asarray(transform, np.float64)
        v = np.asarray(g.vertices, np.float64) @ m[:3, :3].T + m[:3, 3]
        n = _file_normals(g)
        if n is not None:
            n = n @ np.linalg.inv(m[:3, :3])  # normals transform by the inverse transpose
        visual = g.visual
        uv = getattr(visual, "uv", None)
        colors = None
        if getattr(visual, "kind", None) == "vertex":
            colors = np.asarray(visual.vertex_colors, np.float64)[:, :3] / 255.0
        parts.append(dict(vertices=v, faces=np.asarray(g.faces), normals=n,
                          uv=None if uv is None else np.asarray(uv, np.float64),
                          colors=colors, texture=_texture_image(visual)))
    if not parts:
        raise MeshFileError(f"{path}: holds no triangles (not a mesh, or only points/lines)")
    return parts


def _concatenate(parts: list[dict], key: str) -> np.ndarray | None:
    """One array over all parts, or None unless every part has it."""
    if any(p[key] is None for p in parts):
        return None
    return np.concatenate([p[key] for p in parts])


def read_mesh(path, *, with_texture: bool = False):
    """Read OBJ, PLY, STL, glTF or GLB into one :class:`difflight.Mesh` (module doc).

    Polygons are triangulated by the loader. Normals, uv and vertex colours are kept where the
    file has them for every object (otherwise smooth area-weighted normals are computed). STL
    files (separate triangles) get their coincident vertices merged, so they shade smoothly.

    Args:
        path: the file.
        with_texture: also return the base-colour texture as a :class:`difflight.Texture`
            (linear; ``None`` when the file has none): ``(mesh, texture)``. Use it as a material
            field, e.g. ``Material(kd=texture, ...)``. Files whose objects carry different
            textures are refused (no atlas is built).

    Raises:
        FileNotFoundError; :class:`MeshFileError` (a ``ValueError``) naming the file for an
        unknown extension, a file the loader cannot parse, or one without triangles.
    """
    path = Path(path)
    suffix = _suffix(path, "read_mesh")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    trimesh = _trimesh()
    try:
        scene = trimesh.load_scene(str(path), process=False)
    except Exception as err:
        raise MeshFileError(f"{path}: not a readable {suffix[1:].upper()} mesh ({err})") from err
    parts = _parts(scene, path)
    if suffix == ".stl":
        for p in parts:
            merged = trimesh.Trimesh(p["vertices"], p["faces"], process=False)
            merged.merge_vertices()
            p.update(vertices=np.asarray(merged.vertices), faces=np.asarray(merged.faces),
                     normals=None)
    offsets = np.cumsum([0] + [len(p["vertices"]) for p in parts[:-1]])
    faces = np.concatenate([p["faces"] + o for p, o in zip(parts, offsets, strict=True)])
    mesh = Mesh(_concatenate(parts, "vertices"), faces, normals=_concatenate(parts, "normals"),
                uv=_concatenate(parts, "uv"), colors=_concatenate(parts, "colors"))
    if not with_texture:
        return mesh
    images = [p["texture"] for p in parts if p["texture"] is not None]
    if any(not np.array_equal(images[0], im) for im in images[1:]):
        raise MeshFileError(f"{path}: its objects have {len(images)} different textures; "
                            "read_mesh returns one (no atlas): split the file")
    return mesh, (Texture(images[0]) if images else None)


def _to_trimesh(mesh: Mesh, texture: Texture | None):
    trimesh = _trimesh()
    if texture is not None and mesh.uv is None:
        raise ValueError("write_mesh.texture: a texture needs mesh.uv")
    visual = None
    if mesh.uv is not None:
        image = None
        if texture is not None:
            from PIL import Image

            from ._files import srgb_encode

            texels = np.asarray(texture.texels, np.float64)
            texels = np.repeat(texels, 3, axis=-1) if texels.shape[-1] == 1 else texels
            image = Image.fromarray(np.round(srgb_encode(texels) * 255).astype(np.uint8))
        visual = trimesh.visual.TextureVisuals(uv=np.asarray(mesh.uv, np.float64), image=image)
    elif mesh.colors is not None:
        rgb = np.round(np.clip(np.asarray(mesh.colors, np.float64), 0, 1) * 255)
        visual = trimesh.visual.ColorVisuals(vertex_colors=rgb.astype(np.uint8))
    return trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), mesh.faces,
                           vertex_normals=np.asarray(mesh.normals, np.float64), visual=visual,
                           process=False)


def write_mesh(path, mesh: Mesh, *, texture: Texture | None = None,
               overwrite: bool = False) -> None:
    """Write ``mesh`` as OBJ, PLY, STL, glTF or GLB (by the extension), atomically.

    Vertices, faces, normals, and uv (with ``texture``, written sRGB-encoded as 8-bit PNG) or
    else vertex colours (8-bit: quantised to 1/255) are written where the format holds them
    (STL: triangles only). An OBJ's material and texture go beside it (``NAME.mtl``,
    trimesh's texture file name). Refuses to replace files unless ``overwrite``.
    """
    from ._files import atomic_write

    if not isinstance(mesh, Mesh):
        raise TypeError(f"write_mesh.mesh: expected a difflight.Mesh, got {type(mesh).__name__}")
    if texture is not None and not isinstance(texture, Texture):
        raise TypeError(f"write_mesh.texture: expected a difflight.Texture or None, got "
                        f"{type(texture).__name__}")
    path = Path(path)
    suffix = _suffix(path, "write_mesh")
    tm = _to_trimesh(mesh, texture)
    extra: dict[str, bytes] = {}
    if suffix == ".obj":
        from trimesh.exchange.obj import export_obj

        text, extra = export_obj(tm, include_texture=True, return_texture=True,
                                 mtl_name=f"{path.stem}.mtl")
        data = text.encode()
    else:
        data = tm.export(file_type=suffix[1:])
        if isinstance(data, dict):  # .gltf: the JSON plus its buffers
            extra = {k: v for k, v in data.items() if k != "model.gltf"}
            data = data["model.gltf"]
        data = data.encode() if isinstance(data, str) else data
    for name, blob in extra.items():
        with atomic_write(path.parent / name, overwrite=overwrite) as tmp:
            Path(tmp).write_bytes(blob)
    with atomic_write(path, overwrite=overwrite) as tmp:
        Path(tmp).write_bytes(data)
