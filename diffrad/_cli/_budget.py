"""The bytes a solve's outputs will take on disk, checked before the work (the run's size
and memory: ``_pipeline._size``)."""

from __future__ import annotations

from ._outputs import image_bytes


def output_bytes(patches, sensor) -> int:
    """An upper bound of the bytes the solve's outputs take: the image and its estimated
    error as float32 EXR and 8-bit PNG (uncompressed), the patch mesh and the saved solution
    (their arrays uncompressed, twice for the PLY's per-face attributes). Frames are not
    counted (their number follows the solve)."""
    arrays = sum(
        getattr(patches, name).nbytes
        for name in (
            "vertices",
            "faces",
            "patch_tri",
            "area",
            "normal",
            "reflectance",
            "emission",
            "tri_shape",
            "tri_front",
            "tri_back",
            "patch_side",
        )  # fmt: skip
    )
    lights = len(patches.lights)
    # solution and PLY, with B and the error estimate's arrays (3 of B's size and 3 per light)
    total = 3 * arrays + patches.n * 3 * 8 * (2 + 3 + 3 * lights)
    if sensor is not None:  # the image and the error estimate's (as large again)
        total += 2 * image_bytes(*sensor.film().size())
    return int(total)
