"""Stage 3: the form-factor matrix F, a sparse structure shared by every method.

F_ij is the fraction of the energy leaving patch i (diffusely) that arrives directly at the
front of patch j. Methods differ in how they estimate it (see ``FORM_FACTOR_METHODS``); all
return the same CSR structure, so solvers, rendering and the CLI do not care which was used.
"""

from __future__ import annotations

import warnings

from .._core._errors import DiffradError, OptionError, OptionWarning
from .._patches._mesh import Patches
from ._analytic import analytic
from ._disk import disk
from ._hemicube import hemicube
from ._hemisphere import hemisphere
from ._hierarchy import LinkedFormFactors, hierarchical
from ._matrix import FormFactors
from ._raytrace import raytrace
from ._single_plane import single_plane

# Every method: fn(patches, *, show_progress, **options) -> (rows, cols, values of F_ij),
# raytrace's with a fourth: the share of each patch's rays kept (buried ones dropped), or None.
FORM_FACTOR_METHODS = {
    "raytrace": raytrace,  # Monte-Carlo, cosine-weighted rays (Nusselt's analogue)
    "analytic": analytic,  # Stokes/Lambert contour integral + shadow-ray visibility
    "disk": disk,  # Wallace et al. 1989: source samples as disks, one shadow ray each
    "hemisphere": hemisphere,  # Nusselt's analogue on a deterministic stratified grid
    "hemicube": hemicube,  # Cohen & Greenberg 1985: delta form factors, ray-cast item buffer
    "single-plane": single_plane,  # Sillion & Puech 1989: one plane above the patch
    # Hanrahan et al. 1991, Smits et al. 1994: links in a hierarchy of patches and clusters;
    # returns LinkedFormFactors (K = Push L Pull), not CSR.
    "hierarchical": hierarchical,
}


def effective_options(method: str, options: dict) -> dict:
    """The method's settings with its defaults filled in (what the result depends on)."""
    import inspect

    params = inspect.signature(FORM_FACTOR_METHODS[method]).parameters
    full = {
        k: p.default
        for k, p in params.items()
        if p.kind is p.KEYWORD_ONLY and k != "show_progress" and p.default is not p.empty
    }
    unknown = set(options) - set(full)
    if unknown:
        raise DiffradError(f"form-factor method {method!r} takes no option {sorted(unknown)}")
    return {**full, **options}


def compute_form_factors(
    patches: Patches,
    *,
    method: str = "raytrace",
    show_progress: bool = True,
    cluster=None,
    **options,
) -> FormFactors | LinkedFormFactors:
    """Form factors of all patch pairs by ``method``; options are the method's own
    (``raytrace``: ``rays`` (default 1024), ``seed``). ``cluster`` (a
    ``_distributed.ClusterRun``) traces ``raytrace``'s rows in blocks on a Dask cluster: the
    same F bit for bit."""
    if method not in FORM_FACTOR_METHODS:
        names = ", ".join(FORM_FACTOR_METHODS)
        raise OptionError("form_factors", f"choose one of {names}", method)
    if cluster is not None and method != "raytrace":
        raise OptionError("cluster", f"runs method 'raytrace' only, not {method!r}")
    options = effective_options(method, options)
    if patches.specular and "mirror_world" not in options:
        warnings.warn(OptionWarning(
            "form_factors", f"{method}: specular objects only block light (mirror-world "
            "transport needs raytrace form factors)"), stacklevel=2)  # fmt: skip
    if patches.solid is not None and method != "raytrace":
        warnings.warn(OptionWarning(
            "form_factors", f"{method}: patches partly inside solids are taken whole (the "
            "points inside, which no light reaches, darken their means; raytrace leaves them "
            "out)"), stacklevel=2)  # fmt: skip
    if cluster is not None:
        from ._distributed import raytrace_on_cluster

        result = raytrace_on_cluster(patches, cluster, show_progress=show_progress, **options)
    else:
        result = FORM_FACTOR_METHODS[method](patches, show_progress=show_progress, **options)
    if isinstance(result, LinkedFormFactors):
        return result
    rows, cols, values, *share = result  # raytrace adds each row's exposure (solids)
    return FormFactors.from_entries(patches.n, rows, cols, values, method=method, options=options,
                                    exposed_share=share[0] if share else None)  # fmt: skip
