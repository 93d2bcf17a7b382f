"""diffrad: differentiable radiosity on Dr.Jit and Mitsuba 3.

Pipeline: ``load_scene`` -> ``make_patches`` -> ``compute_form_factors`` -> ``solve`` ->
``render``; ``solve_scene(path, Settings(...))`` runs all of it as ``diffrad solve`` does.
No Mitsuba variant is selected on import: call ``set_variant`` first.
"""

from ._core._compare import REL_EPSILON, ImageError, compare_images, error_image
from ._core._errors import DiffradError, OptionError, OptionWarning
from ._core._llvm import find_libllvm
from ._core._variant import set_variant
from ._formfactors._compute import FORM_FACTOR_METHODS, compute_form_factors
from ._formfactors._direct import compute_direct_light
from ._formfactors._matrix import FormFactors
from ._formfactors._raytrace import DEFAULT_RAYS
from ._inverse._fit import FitResult, fit, fit_problem
from ._inverse._mapfit import fit_maps
from ._patches._mesh import Patches, make_patches
from ._pipeline._presets import QUALITY
from ._pipeline._run import SceneSolution, solve_scene
from ._pipeline._settings import Settings
from ._render._view import render, render_reference
from ._scene._load import Scene, Shape, load_scene
from ._solvers._progressive import progressive
from ._solvers._relight import LightBasis, light_basis
from ._solvers._solve import METHODS, SOLVERS, KrylovSolution, Solution, choose_method, solve
from ._solvers._southwell import southwell

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_RAYS",
    "FORM_FACTOR_METHODS",
    "METHODS",
    "SOLVERS",
    "REL_EPSILON",
    "DiffradError",
    "OptionError",
    "OptionWarning",
    "QUALITY",
    "SceneSolution",
    "Settings",
    "FitResult",
    "FormFactors",
    "ImageError",
    "KrylovSolution",
    "LightBasis",
    "Patches",
    "Scene",
    "Shape",
    "Solution",
    "choose_method",
    "compare_images",
    "compute_direct_light",
    "compute_form_factors",
    "error_image",
    "find_libllvm",
    "fit",
    "fit_maps",
    "fit_problem",
    "light_basis",
    "load_scene",
    "make_patches",
    "render",
    "render_reference",
    "progressive",
    "set_variant",
    "solve",
    "solve_scene",
    "southwell",
]
