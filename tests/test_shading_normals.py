"""A mesh's vertex normals shade it, as in Mitsuba (issue 12): the light at the pixel and the
coating's lobes use the interpolated normal, while the patches stay flat. Checked against
Mitsuba's path tracer of the same file on a coarse smooth-shaded cylinder (8 facets of 45
degrees, so flat shading is off by up to cos(22.5) = 8% and more at grazing light)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

import diffrad

SECTIONS = 8
SENSOR = (
    '<sensor type="perspective"><float name="fov" value="40"/><transform name="to_world">'
    '<lookat origin="0, 0, 3" target="0, 0, 0" up="0, 1, 0"/></transform>'
    '<film type="hdrfilm"><integer name="width" value="48"/><integer name="height" '
    'value="48"/><rfilter type="box"/></film><sampler type="independent"><integer '
    'name="sample_count" value="64"/></sampler></sensor>'
)


def _cylinder_obj(path, radius=0.5, length=2.0):
    """A closed cylinder along y of SECTIONS facets with radial vertex normals, and flat caps
    (their own vertices and normals), outward winding. Closed, so that rays which a tilted
    shading hemisphere sends behind a facet end inside it, for Mitsuba and diffrad alike."""
    a = 2 * np.pi * (np.arange(SECTIONS) + 0.5) / SECTIONS
    ring = np.stack([np.cos(a), np.zeros(SECTIONS), np.sin(a)], 1)
    half = np.array([0, length / 2, 0])
    v = np.concatenate([radius * ring - half, radius * ring + half] * 2 + [[-half, half]])
    axis = np.array([[0, 1, 0]] * SECTIONS)
    n = np.concatenate([ring, ring, -axis, axis, [[0, -1, 0], [0, 1, 0]]])
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in v]
    lines += [f"vn {x:.9f} {y:.9f} {z:.9f}" for x, y, z in n]

    def face(*corners):  # 0-based vertex = normal index
        return "f " + " ".join(f"{c + 1}//{c + 1}" for c in corners)

    s, c0, c1 = SECTIONS, 4 * SECTIONS, 4 * SECTIONS + 1
    for i in range(s):
        j = (i + 1) % s
        lines += [face(i, s + i, j), face(j, s + i, s + j)]  # the side
        lines += [face(c0, 2 * s + i, 2 * s + j), face(c1, 3 * s + j, 3 * s + i)]  # the caps
    path.write_text("\n".join(lines) + "\n")


def _scene(tmp_path, bsdf: str, lights: str):
    _cylinder_obj(tmp_path / "cylinder.obj")
    path = tmp_path / "scene.xml"
    path.write_text(
        '<scene version="3.0.0"><integrator type="path"/><shape type="obj" id="cylinder">'
        f'<string name="filename" value="cylinder.obj"/>{bsdf}</shape>{lights}{SENSOR}</scene>'
    )
    scene = diffrad.load_scene(str(path))
    patches = diffrad.compute_direct_light(
        diffrad.make_patches(scene, max_edge=0.25), samples=64, show_progress=False
    )
    ff = diffrad.compute_form_factors(patches, rays=64, show_progress=False)
    return scene, patches, diffrad.solve(patches, ff).radiosity


def _cylinder_pixels(scene):
    """Pixels whose centre ray meets the cylinder."""
    import mitsuba as mi

    width = 48
    ys, xs = np.mgrid[0:width, 0:width]
    pos = mi.Point2f(mi.Float(((xs + 0.5) / width).ravel()), mi.Float(((ys + 0.5) / width).ravel()))
    ray, _ = scene.mi_scene.sensors()[0].sample_ray(0.0, 0.0, pos, mi.Point2f(0.5))
    return np.array(scene.mi_scene.ray_intersect(ray).is_valid()).reshape(width, width)


def test_directional_light_at_the_pixel_follows_the_shading_normal(tmp_path):
    """A diffuse cylinder under a directional light: every pixel inside its outline is
    rho / pi E cos of the light against the interpolated normal, which the path tracer also
    shows (the cylinder is convex: no light comes back). The mean squared difference over
    those pixels must be within 1.5 times what the two images' own noise gives (from a second
    seed of each; ~500 pixels put the ratio's spread near 6%). Flat triangles are off by a
    relative RMS of 13% there, 50 times the noise."""
    scene, patches, B = _scene(
        tmp_path,
        '<bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf>',
        '<emitter type="directional"><vector name="direction" x="-1" y="0" z="-0.5"/>'
        '<rgb name="irradiance" value="1"/></emitter>',
    )
    assert patches.vertex_normals is not None
    inner = binary_erosion(_cylinder_pixels(scene), iterations=2)  # no outline pixels
    ours = [np.asarray(diffrad.render(patches, B, scene.mi_scene, spp=64, seed=k,
                                      show_progress=False))[inner] for k in (0, 1)]  # fmt: skip
    truth = [np.asarray(diffrad.render_reference(scene.mi_scene, spp=64, seed=100 + k,
                                                 show_progress=False))[inner]
             for k in (0, 1)]  # fmt: skip
    assert inner.sum() > 300 and truth[0].mean() > 0.05
    msd = np.mean((ours[0] - truth[0]) ** 2)
    noise = np.mean((ours[0] - ours[1]) ** 2) / 2 + np.mean((truth[0] - truth[1]) ** 2) / 2
    assert msd <= 1.5 * noise + (1e-6 * truth[0].mean()) ** 2, (msd, noise)  # + float32 rounding


@pytest.mark.parametrize(("eye_pass", "gather"), [("mitsuba", 0), ("diffrad", 1)])
def test_coating_reflects_along_the_shading_normal(tmp_path, eye_pass, gather):
    """A glossy rough plastic cylinder (alpha 0.05) reflecting an area light beside it under a
    dim sky: where a pixel's coating sends its rays depends on the normal that shades it.
    The mean over the cylinder's pixels must agree with the path tracer's within five
    standard errors of the two (each from four independent renders); with flat triangles
    both eye passes show it 4.5% dark (about 80 standard errors)."""
    scene, patches, B = _scene(
        tmp_path,
        '<bsdf type="roughplastic"><float name="alpha" value="0.05"/>'
        '<rgb name="diffuse_reflectance" value="0.3"/></bsdf>',
        '<emitter type="constant"><rgb name="radiance" value="0.2"/></emitter>'
        '<shape type="rectangle"><transform name="to_world"><rotate y="1" angle="-60"/>'
        '<translate x="2" z="1.5"/></transform><emitter type="area"><rgb name="radiance" '
        'value="3"/></emitter></shape>',
    )
    on = _cylinder_pixels(scene)

    def mean_se(images):
        v = np.array([im[on].mean() for im in images], dtype=np.float64)
        return v.mean(), v.std(ddof=1) / math.sqrt(len(v))

    ours = mean_se(
        [np.asarray(diffrad.render(patches, B, scene.mi_scene, spp=64, seed=k, eye_pass=eye_pass,
                                   final_gather=gather, show_progress=False)) for k in range(4)]
    )  # fmt: skip
    truth = mean_se(
        [np.asarray(diffrad.render_reference(scene.mi_scene, spp=64, seed=100 + k,
                                             show_progress=False)) for k in range(4)]
    )  # fmt: skip
    assert abs(ours[0] - truth[0]) <= 5 * math.hypot(ours[1], truth[1]), (ours, truth)
