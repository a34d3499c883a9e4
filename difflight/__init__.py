"""difflight: a differentiable real-time lighting model for inverse shading, in JAX."""

from . import scenes as scenes
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._camera import Camera as Camera
from ._camera import look_at as look_at
from ._compile import compiler_options as compiler_options
from ._fog import Exp2Fog as Exp2Fog
from ._fog import ExpFog as ExpFog
from ._fog import LinearFog as LinearFog
from ._gbuffer import GBuffer as GBuffer
from ._lights import AbstractLight as AbstractLight
from ._lights import DirectionalLight as DirectionalLight
from ._lights import PointLight as PointLight
from ._lights import SpotLight as SpotLight
from ._material import Material as Material
from ._mesh import Mesh as Mesh
from ._mesh import Texture as Texture
from ._mesh import vertex_normals as vertex_normals
from ._perspective import PerspectiveCamera as PerspectiveCamera
from ._raster import Fragments as Fragments
from ._raster import barycentrics as barycentrics
from ._raster import interpolate as interpolate
from ._raster import interpolate_attribute as interpolate_attribute
from ._raster import rasterize as rasterize
from ._scene import Scene as Scene
from ._shade import check_scene as check_scene
from ._shade import check_visibility as check_visibility
from ._shade import precision as precision
from ._shade import shade as shade
from ._shade_mesh import SHADING_MODELS as SHADING_MODELS
from ._shade_mesh import face_gbuffer as face_gbuffer
from ._shade_mesh import shade_mesh as shade_mesh
from ._shade_mesh import vertex_gbuffer as vertex_gbuffer
from ._visibility import face_samples as face_samples
from ._visibility import visibility as visibility
from ._visibility import visibility_at as visibility_at

__version__ = "0.1.0"
