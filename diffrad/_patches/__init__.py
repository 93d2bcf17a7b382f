"""Stage 2, patches.

In: ``Scene``. Out: ``Patches`` (``_mesh``): the patch mesh (triangles subdivided to
``max_edge``, a patch per side of two-sided shapes) with per-patch reflectance rho, emission
E, area, normal and shape id (a split BSDF's patches take its diffuse lobe's albedo), plus
what is carried along for tracing: specular objects, split BSDFs (``glossy``), non-area
emitters (``lights``) and, once traced, their direct ``irradiance``.
"""
