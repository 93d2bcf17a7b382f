"""The direct light of non-area emitters in blocks of patches on a Dask cluster
(``_formfactors._distributed.direct_light_on_cluster``): the in-process irradiance, its part
per emitter and the sky guide bit for bit, on any number of workers and for any blocks; a
worker that cannot load the scene, or loads other emitters, fails the run in one line.

The clusters are local worker processes (``LocalCluster``), started and stopped here."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from conftest import SCENES

import diffrad
from diffrad._core._cluster import cluster_client
from diffrad._core._errors import DiffradError
from diffrad._formfactors import _distributed
from diffrad._formfactors._direct import LightTracer, assemble_light, compute_direct_light
from diffrad._formfactors._distributed import ClusterRun, SceneSource, direct_light_on_cluster
from diffrad._pipeline._settings import Settings

SAMPLES = 32  # enough that a reseeded or reordered sample would change H
OPTIONS = {"samples": SAMPLES, "seed": 7, "max_bounces": 8}
# A point light and a sky: shadow rays to both, the sky guide, and (where the scene has
# specular objects or coatings) the cosine rays through them to the sky.
LIGHTS = (
    '<emitter type="point"><point name="position" x="0.1" y="0.2" z="0.5"/>'
    '<rgb name="intensity" value="2, 1.5, 1"/></emitter>'
    '<emitter type="constant"><rgb name="radiance" value="0.8, 0.9, 1.0"/></emitter>'
)


def _lit_scene(folder, name: str) -> str:
    text = (SCENES / f"{name}.xml").read_text().replace("</scene>", LIGHTS + "</scene>")
    path = folder / f"{name}_lit.xml"
    path.write_text(text)
    return str(path)


def _patches(path):
    return diffrad.make_patches(diffrad.load_scene(path))


def _identical(a, b):
    for name in ("irradiance", "light_irradiance", "sky_guide"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.fixture(scope="module")
def specular_lit(tmp_path_factory):
    """The open Cornell box with a mirror and a glass sphere: the caustic pass runs."""
    return _lit_scene(tmp_path_factory.mktemp("scenes"), "cornell_specular")


@pytest.mark.parametrize("scene", ["cornell_box", "cornell_specular", "cornell_roughplastic"])
def test_blocks_of_any_size_assemble_to_the_in_process_light(scene, tmp_path):
    """Blocks of 1 to 777 patches in kernels of 37 patches, assembled in reverse order: one
    in-process pass bit for bit (solids bury points in the box, the specular scene and the
    rough plastic's coatings send cosine rays to the sky)."""
    patches = _patches(_lit_scene(tmp_path, scene))
    alone = compute_direct_light(patches, **OPTIONS)
    tracer = LightTracer(patches, **OPTIONS)
    tracer.per_chunk = 37
    edges = [0, 1, 2, 39, 500, 777, patches.n]
    blocks = [tracer.trace(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    total, shadow, guide = assemble_light(blocks[::-1], patches.n)
    _identical(alone, patches.with_sources(irradiance=total, light_irradiance=shadow,
                                           sky_guide=guide))  # fmt: skip
    assert alone.irradiance.max() > 0 and alone.sky_guide is not None


def test_two_workers_give_the_in_process_light(two_workers, specular_lit, monkeypatch):
    """Bit-identical H, its part per emitter and the sky guide on 2 workers, in the default
    blocks and in blocks of 97 patches, each worker building its tracer once; the form
    factors of the lit patches that follow reuse the arrays shipped for the light."""
    patches = _patches(specular_lit)
    alone = compute_direct_light(patches, **OPTIONS)
    before = two_workers.run(lambda: _distributed._LOADS[0])
    scatters = []
    scatter = _distributed.broadcast
    monkeypatch.setattr(_distributed, "broadcast", lambda *a: scatters.append(1) or scatter(*a))
    run = ClusterRun(two_workers, SceneSource(specular_lit)).prepare()
    spread = direct_light_on_cluster(patches, run, show_progress=False, **OPTIONS)
    _identical(alone, spread)
    assert len(run.light_blocks) >= 8  # several blocks per worker
    run.block_rows = 97
    _identical(alone, direct_light_on_cluster(patches, run, show_progress=False, **OPTIONS))
    after = two_workers.run(lambda: _distributed._LOADS[0])
    assert [after[w] - before[w] for w in after] == [1, 1]
    assert run.held is not None and len(scatters) == 1
    ff = diffrad.compute_form_factors(spread, rays=16, show_progress=False, cluster=run)
    assert len(scatters) == 1 and run.held is None  # shipped once, freed after F
    np.testing.assert_array_equal(
        ff.values, diffrad.compute_form_factors(patches, rays=16, show_progress=False).values
    )


def test_a_worker_that_cannot_load_the_scene_fails_in_one_line(two_workers, tmp_path):
    path = _lit_scene(tmp_path, "cornell_box")
    patches = _patches(path)
    shutil.move(path, tmp_path / "gone.xml")
    run = ClusterRun(two_workers, SceneSource(path))
    with pytest.raises(DiffradError) as info:
        direct_light_on_cluster(patches, run, show_progress=False, **OPTIONS)
    message = str(info.value)
    assert "\n" not in message and "cannot load the scene" in message
    assert path in message
    assert any(address in message for address in two_workers.scheduler_info()["workers"])


def test_patches_relit_with_other_emitters_are_refused(two_workers, specular_lit):
    """Patches whose emitters are not the scene file's (here its point light alone): the
    workers would trace the file's emitters, so the run says so in one line."""
    patches = _patches(specular_lit)
    relit = patches.with_sources(lights=patches.lights[:1])
    run = ClusterRun(two_workers, SceneSource(specular_lit))
    with pytest.raises(DiffradError, match="emitters it loaded .* differ") as info:
        direct_light_on_cluster(relit, run, show_progress=False, **OPTIONS)
    assert "\n" not in str(info.value)


def test_solve_scene_lights_the_patches_on_the_cluster(two_workers, specular_lit):
    """``solve_scene(..., cluster=client)``: the direct-light stage runs on the workers and
    gives the in-process irradiance bit for bit."""
    settings = Settings(quality="draft", render=False, error_estimate=False, light_samples=16)
    here = diffrad.solve_scene(specular_lit, settings, cache=False, show_progress=False)
    there = diffrad.solve_scene(specular_lit, settings, cache=False, show_progress=False,
                                cluster=two_workers)  # fmt: skip
    _identical(here.patches, there.patches)
    assert there.timings["direct_light"] > 0


@pytest.mark.slow
def test_one_worker_gives_the_in_process_light(specular_lit):
    patches = _patches(specular_lit)
    alone = compute_direct_light(patches, **OPTIONS)
    with cluster_client(workers=1) as client:
        client.wait_for_workers(1, timeout=60)
        run = ClusterRun(client, SceneSource(specular_lit))
        _identical(alone, direct_light_on_cluster(patches, run, show_progress=False, **OPTIONS))


def test_the_error_estimate_lights_its_meshes_on_the_cluster(two_workers, specular_lit,
                                                              monkeypatch):  # fmt: skip
    """The estimate's replica and coarse meshes are lit on the workers too: each lighting
    the cluster did is the in-process one bit for bit, and the terms solved from it are the
    in-process run's."""
    settings = Settings(quality="draft", render=False, light_samples=16, rays=32)
    here = diffrad.solve_scene(specular_lit, settings, cache=False, show_progress=False)
    calls = []  # (patches given, their options, patches lit on the cluster)
    on_cluster = _distributed.direct_light_on_cluster

    def spy(p, cluster, **options):
        lit = on_cluster(p, cluster, **options)
        calls.append((p, options, lit))
        return lit

    monkeypatch.setattr(_distributed, "direct_light_on_cluster", spy)
    there = diffrad.solve_scene(specular_lit, settings, cache=False, show_progress=False,
                                cluster=two_workers)  # fmt: skip
    # The run's own patches, the replica's (the same mesh) and the two coarse solves' mesh.
    sizes = [p.n for p, _, _ in calls]
    assert len(sizes) == 4 and sizes[0] == sizes[1] > sizes[2] == sizes[3], sizes
    for p, options, lit in calls:
        _identical(compute_direct_light(p, **options), lit)
    assert here.terms.light_noise is not None and here.terms.coarse_light is not None
    # The solves are float32 with parallel scatter-adds, whose order varies between runs: B
    # agrees to float32 rounding (eps 6e-8) carried through the iterations, here bounded by
    # 1e-5 of B's largest value, and the terms (differences of B's) to that absolute scale.
    scale = 1e-5 * float(np.abs(here.radiosity).max())
    for name, array in here.terms.arrays().items():
        np.testing.assert_allclose(getattr(there.terms, name), array, rtol=0, atol=scale,
                                   err_msg=name)  # fmt: skip
