"""Stage 5, rendering.

In: ``Patches``, B (a ``Solution``'s radiosity) and a Mitsuba scene's sensor. Out: an image
(H, W, 3) float32, or the camera weights P with image = P B (``_camera``). ``_view`` shows
the solution (or Mitsuba's path tracer for a reference), ``_eyepass`` traces eye rays through
specular objects and does the final gather, ``_shading`` is what a ray sees on a patch,
``_texture`` the detail of textured shapes inside their patches (every view shows it) and
``_passes`` renders in passes with the film's own filter.
"""
