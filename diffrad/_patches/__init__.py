"""Stage 2, patches.

In: ``Scene``. Out: ``Patches`` (``_mesh``): the patch mesh (triangles subdivided to
``max_edge``, a patch per side of two-sided shapes) with per-patch reflectance rho, emission
E, area, normal and shape id, plus the specular objects carried along for tracing.
"""
