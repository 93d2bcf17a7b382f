"""diffrad: differentiable radiosity on Dr.Jit and Mitsuba 3.

Pipeline: ``load_scene`` -> ``make_patches`` -> ``compute_form_factors`` -> ``solve`` ->
``render``. No Mitsuba variant is selected on import: call ``set_variant`` first.
"""

from ._compare import REL_EPSILON, ImageError, compare_images, error_image
from ._errors import DiffradError
from ._ff_raytrace import DEFAULT_RAYS
from ._fit import FitResult, fit, fit_problem
from ._formfactors import FORM_FACTOR_METHODS, FormFactors, compute_form_factors
from ._llvm import find_libllvm
from ._patches import Patches, make_patches
from ._progressive import progressive
from ._relight import LightBasis, light_basis
from ._render import render, render_reference
from ._scene import Scene, Shape, load_scene
from ._solve import METHODS, SOLVERS, Solution, solve
from ._southwell import southwell
from ._variant import set_variant

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_RAYS",
    "FORM_FACTOR_METHODS",
    "METHODS",
    "SOLVERS",
    "REL_EPSILON",
    "DiffradError",
    "FitResult",
    "FormFactors",
    "ImageError",
    "LightBasis",
    "Patches",
    "Scene",
    "Shape",
    "Solution",
    "compare_images",
    "compute_form_factors",
    "error_image",
    "find_libllvm",
    "fit",
    "fit_problem",
    "light_basis",
    "load_scene",
    "make_patches",
    "render",
    "render_reference",
    "progressive",
    "set_variant",
    "solve",
    "southwell",
]
