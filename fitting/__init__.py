"""fitting: recover material and light parameters of a difflight scene from images.

Built only on difflight's public API. The main entry point is :func:`fit`::

    import difflight as dl, fitting
    result = fitting.fit(scene, fitting.Observation(gbuffer, target),
                         free=lambda s: (s.material.kd, s.lights[0].position))
    print(result.report())
"""

from . import report as report
from ._batch import BATCH_AXIS as BATCH_AXIS
from ._batch import BatchResult as BatchResult
from ._batch import batch_mesh as batch_mesh
from ._batch import fit_batch as fit_batch
from ._maps import MapConditioning as MapConditioning
from ._maps import MapsResult as MapsResult
from ._maps import MapsRESULTS as MapsRESULTS
from ._maps import fit_maps as fit_maps
from ._maps import map_conditioning as map_conditioning
from ._maps import render_images as render_images
from ._maps_problem import MapsTestProblem as MapsTestProblem
from ._maps_problem import maps_test_problem as maps_test_problem
from ._mesh_fit import MeshObservation as MeshObservation
from ._mesh_maps import MeshMapsResult as MeshMapsResult
from ._mesh_maps import MeshMapsRESULTS as MeshMapsRESULTS
from ._mesh_maps import fit_mesh_maps as fit_mesh_maps
from ._mesh_maps import mesh_maps_jacobian as mesh_maps_jacobian
from ._params import CONSTRAINT_NAMES as CONSTRAINT_NAMES
from ._params import AbstractConstraint as AbstractConstraint
from ._params import AtMost as AtMost
from ._params import Identity as Identity
from ._params import Interval as Interval
from ._params import Positive as Positive
from ._params import from_bounds as from_bounds
from ._problem import Observation as Observation
from ._problem import Problem as Problem
from ._problem import make_problem as make_problem
from ._schedule import DOWNSAMPLE_METHODS as DOWNSAMPLE_METHODS
from ._schedule import PyramidResult as PyramidResult
from ._schedule import downsample as downsample
from ._schedule import fit_pyramid as fit_pyramid
from ._schedule import subsample as subsample
from ._solve import SOLVERS as SOLVERS
from ._solve import FitError as FitError
from ._solve import FitResult as FitResult
from ._solve import History as History
from ._solve import IdentifiabilityWarning as IdentifiabilityWarning
from ._solve import StalledFitWarning as StalledFitWarning
from ._solve import analyse as analyse
from ._solve import default_tolerance as default_tolerance
from ._solve import fit as fit
from ._solve import iterate as iterate
from ._solve import make_solver as make_solver
