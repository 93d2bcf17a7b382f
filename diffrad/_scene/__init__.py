"""Stage 1, scene loading and materials.

In: a Mitsuba 3 XML file. Out: ``Scene`` (``_load``): world-space triangle ``Shape``s with
their BSDF and emitter, the specular objects, the non-area emitters, the skipped shapes and
the Mitsuba scene (sensors, references). ``_tessellate`` turns spheres, disks and cylinders
into triangles; ``_materials`` decides which BSDFs are diffuse patches, which are split
(diffuse lobe and the rest) and which make specular objects, and samples albedos.
"""
