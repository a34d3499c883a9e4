"""difflight: a differentiable real-time lighting model for inverse shading, in JAX."""

from . import scenes as scenes
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._camera import Camera as Camera
from ._camera import look_at as look_at
from ._compile import compiler_options as compiler_options
from ._fog import LinearFog as LinearFog
from ._gbuffer import GBuffer as GBuffer
from ._lights import AbstractLight as AbstractLight
from ._lights import DirectionalLight as DirectionalLight
from ._lights import PointLight as PointLight
from ._lights import SpotLight as SpotLight
from ._material import Material as Material
from ._scene import Scene as Scene
from ._shade import shade as shade

__version__ = "0.1.0"
