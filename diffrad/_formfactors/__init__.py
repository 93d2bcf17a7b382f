"""Stage 3, form factors.

In: ``Patches``. Out: ``FormFactors`` (``_matrix``): F as one CSR matrix, whichever method
estimated it. ``_compute`` holds the method registry and ``compute_form_factors``; one module
per method (``_raytrace``, ``_analytic``, ``_disk``, ``_hemicube``, ``_hemisphere``,
``_single_plane``); ``_tracing`` is the shared Mitsuba tracer (one mesh of all patches) and
``_specular`` the mirror-world transport through specular objects, both also used by the
solvers and the renderer; ``_direct`` traces the direct light of point, spot, directional
and environment emitters (``Patches.irradiance``); ``_cache`` keys F by geometry and
settings.
"""
