"""Form factors in row blocks on a Dask cluster (``_formfactors._distributed``): the same F
bit for bit as in-process, whichever workers trace which rows, also when one is killed; a
worker that cannot load the scene fails the run in one line naming it and the file.

The clusters are local worker processes (``LocalCluster``), started and stopped here."""

from __future__ import annotations

import os
import shutil
import signal

import numpy as np
import pytest
from conftest import SCENES

import diffrad
from diffrad._cli import _sweep
from diffrad._core._cluster import check_cluster_options, cluster_client
from diffrad._core._errors import DiffradError
from diffrad._formfactors import _distributed, _raytrace
from diffrad._formfactors._distributed import ClusterRun, SceneSource, block_edges
from diffrad._formfactors._raytrace import RowTracer, assemble

RAYS = 128  # enough hits per row that a reordered or reseeded ray would change F


def _patches(path):
    return diffrad.make_patches(diffrad.load_scene(str(path)))


def _identical(a, b):
    """Bit-identical CSR form factors (the target: no sum whose order depends on blocks)."""
    for name in ("indptr", "indices", "values"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    if a.exposed_share is None:
        assert b.exposed_share is None
    else:
        np.testing.assert_array_equal(a.exposed_share, b.exposed_share)


# ---------------------------------------------------------------------------------------------
# Rows do not depend on their block (in-process, no cluster)


@pytest.mark.parametrize("scene", ["cornell_box.xml", "cornell_specular.xml", "gold"])
def test_blocks_of_any_size_assemble_to_the_same_form_factors(scene, tmp_path):
    """Blocks of 1 to 1277 rows, traced in kernels of 101 patches' rays, in reverse order: the
    arrays of one in-process pass (one kernel), bit for bit. The mirror-world scene covers the
    PCG32 streams (seeded by the global ray index, not the lane); the gold mirror, F per
    colour channel (a row's channels from its own rays only)."""
    if scene == "gold":  # the specular box with a coloured (gold) conductor
        text = (SCENES / "cornell_specular.xml").read_text()
        path = tmp_path / "gold.xml"
        path.write_text(text.replace('value="none"', 'value="Au"', 1))
    else:
        path = SCENES / scene
    patches = _patches(path)
    whole = _raytrace.raytrace(patches, rays=RAYS, show_progress=False)
    tracer = RowTracer(patches, rays=RAYS)
    tracer.per_chunk = 101
    edges = [0, 1, 2, 39, 500, 1777, patches.n]
    blocks = [tracer.trace(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    parts = assemble(blocks[::-1], patches.n)
    for x, y in zip(whole, parts, strict=True):
        if x is None:
            assert y is None
        else:
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
    if scene == "gold":
        assert whole[2].ndim == 2  # the test reached the per-channel path


def test_block_edges_tile_the_rows():
    edges = block_edges(1000, 1024, 2, None)
    assert edges[0] == 0 and edges[-1] == 1000 and len(edges) - 1 >= 8
    assert block_edges(10, 4, 1, 3) == [0, 3, 6, 9, 10]
    with pytest.raises(DiffradError, match="block_rows=0"):
        block_edges(10, 4, 1, 0)


@pytest.mark.parametrize(
    ("workers", "scheduler", "match"),
    [(0, None, "workers=0"), (1.5, None, "workers=1.5"), (True, None, "workers=True"),
     (2, "tcp://x:1", "not both"), (None, " ", "scheduler=")],
)  # fmt: skip
def test_cluster_options_are_checked(workers, scheduler, match):
    with pytest.raises(DiffradError, match=match):
        check_cluster_options(workers, scheduler)


def test_no_workers_and_no_scheduler_is_in_process(monkeypatch):
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    with cluster_client() as client:
        assert client is None


# ---------------------------------------------------------------------------------------------
# On a cluster


@pytest.mark.parametrize(("ship", "rays"), [(True, RAYS), (False, RAYS + 1)])
def test_two_workers_give_the_in_process_form_factors(two_workers, cornell_path, ship, rays):
    """Bit-identical F on 2 workers, with the patches shipped or rebuilt on the workers
    (another ray count: a new tracer), each worker loading the scene once; B within 1e-9
    relative.
    B is solved in float64: the solver's parallel reductions are not bit-reproducible from
    run to run (two in-process float32 solves of one F differ by up to 1e-7 relative, float64
    ones by 3e-16), so 1e-9 bounds that and would catch any change of F."""
    patches = _patches(cornell_path)
    alone = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    before = two_workers.run(lambda: _distributed._LOADS[0])
    run = ClusterRun(two_workers, SceneSource(cornell_path), ship=ship)
    if ship:  # as the command line does: the workers load the scene while this goes on
        run.prepare()
    spread = diffrad.compute_form_factors(patches, rays=rays, show_progress=False, cluster=run)
    _identical(alone, spread)
    assert (run.shipped_bytes > 0) == ship
    assert len(run.blocks) >= 8  # several blocks per worker: the grouping was exercised
    assert spread.options == alone.options  # the cache key does not see the cluster
    after = two_workers.run(lambda: _distributed._LOADS[0])
    loads = [after[w] - before[w] for w in after]
    assert loads == [1, 1], loads  # one load per worker, however many blocks
    b0 = diffrad.solve(patches, alone, precision="float64").radiosity
    b1 = diffrad.solve(patches, spread, precision="float64").radiosity
    np.testing.assert_allclose(b1, b0, rtol=1e-9, atol=0)


def test_workers_load_a_scene_with_an_exr_texture(two_workers):
    """An EXR texture loads on the workers (in a Dr.Jit pool of one thread, Mitsuba's EXR
    reader hangs: the embedded cluster gives each worker two threads at least)."""
    path = SCENES / "pane_wall.xml"
    patches = _patches(path)
    alone = diffrad.compute_form_factors(patches, rays=16, show_progress=False)
    run = ClusterRun(two_workers, SceneSource(str(path)))
    _identical(alone, diffrad.compute_form_factors(patches, rays=16, show_progress=False,
                                                   cluster=run))  # fmt: skip


def test_a_worker_that_cannot_load_the_scene_fails_in_one_line(two_workers, tmp_path):
    """The client has its patches; the workers find no file: one DiffradError line naming a
    worker (its address) and the file."""
    path = tmp_path / "cornell_box.xml"
    shutil.copy(SCENES / "cornell_box.xml", path)
    patches = _patches(path)
    path.unlink()
    run = ClusterRun(two_workers, SceneSource(str(path)))
    with pytest.raises(DiffradError) as info:
        diffrad.compute_form_factors(patches, rays=16, show_progress=False, cluster=run)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message
    assert any(address in message for address in two_workers.scheduler_info()["workers"])


def test_patches_the_workers_cannot_rebuild_are_refused(two_workers, cornell_path):
    """Patches built with other settings than the source says, rebuilt on the workers: their
    geometry hash differs, and the run says so instead of returning another geometry's F."""
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=2.0)
    run = ClusterRun(two_workers, SceneSource(cornell_path), ship=False)
    with pytest.raises(DiffradError, match="differ from the client's"):
        diffrad.compute_form_factors(patches, rays=16, show_progress=False, cluster=run)


def test_shipped_patches_need_only_the_scene_file(two_workers, cornell_path):
    """Shipped, patches made with other settings (here a coarser --max-edge) give the
    in-process F; shipped with another scene file (its specular objects differ), refused."""
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=2.0)
    alone = diffrad.compute_form_factors(patches, rays=64, show_progress=False)
    run = ClusterRun(two_workers, SceneSource(cornell_path))
    _identical(alone, diffrad.compute_form_factors(patches, rays=64, show_progress=False,
                                                   cluster=run))  # fmt: skip
    other = ClusterRun(two_workers, SceneSource(str(SCENES / "cornell_specular.xml")))
    with pytest.raises(DiffradError, match="the scene file differs there"):
        diffrad.compute_form_factors(patches, rays=64, show_progress=False, cluster=other)


def test_only_raytrace_runs_on_a_cluster(two_workers, cornell_path):
    patches = _patches(cornell_path)
    run = ClusterRun(two_workers, SceneSource(cornell_path))
    with pytest.raises(DiffradError, match="cluster: runs method 'raytrace' only"):
        diffrad.compute_form_factors(patches, method="hemicube", cluster=run)


@pytest.mark.slow
@pytest.mark.parametrize("ship", [False, True])
def test_a_killed_worker_leaves_the_form_factors_unchanged(cornell_path, ship):
    """A worker killed (SIGKILL) while it holds blocks: the scheduler gives them to the other
    worker (and the nanny restarts it), and F is the in-process F bit for bit; shipped
    patches live on on the other worker (a broadcast: every worker holds them)."""
    patches = _patches(cornell_path)
    alone = diffrad.compute_form_factors(patches, rays=1024, show_progress=False)
    killed = []
    with cluster_client(workers=2) as client:
        client.wait_for_workers(2, timeout=60)

        def kill_one(done, total):
            if killed:
                return
            busy = [a for a, keys in client.processing().items() if keys]
            assert busy, "no worker held a block when one was to be killed"
            pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
            os.kill(pid, signal.SIGKILL)
            killed.append((pid, done, total))

        run = ClusterRun(client, SceneSource(cornell_path), block_rows=100, on_block=kill_one,
                         ship=ship)  # fmt: skip
        spread = diffrad.compute_form_factors(patches, rays=1024, show_progress=False,
                                              cluster=run)  # fmt: skip
    ((pid, done, total),) = killed
    assert done < total  # killed mid-run, with blocks left
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    _identical(alone, spread)


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 4])
def test_one_and_four_workers_give_the_in_process_form_factors(cornell_path, workers):
    patches = _patches(cornell_path)
    alone = diffrad.compute_form_factors(patches, rays=RAYS, show_progress=False)
    with cluster_client(workers=workers) as client:
        client.wait_for_workers(workers, timeout=60)
        run = ClusterRun(client, SceneSource(cornell_path))
        spread = diffrad.compute_form_factors(patches, rays=RAYS, show_progress=False,
                                              cluster=run)  # fmt: skip
    _identical(alone, spread)


# ---------------------------------------------------------------------------------------------
# Sweeps: each case a whole ``diffrad solve`` process, as tasks on the cluster


def test_sweep_cases_cross_scenes_and_grid(tmp_path):
    grid = _sweep.parse_grid(["rays=16,32", "solver=jacobi"])
    fixed = {"no-render": []}
    cases = _sweep.solve_cases(["a/box.xml", "b/room.xml"], str(tmp_path), grid, fixed)
    assert [c.name for c in cases] == ["box-000", "box-001", "room-000", "room-001"]
    assert cases[1].settings == {"scene": "box", "rays": "32", "solver": "jacobi"}
    argv = cases[1].argv
    assert argv[0] == "solve" and argv[argv.index("--out") + 1] == cases[1].folder
    assert argv[-5:] == ("--no-render", "--rays", "32", "--solver", "jacobi")
    assert len({c.folder for c in cases}) == 4  # a folder each: cases run at once
    for bad in (["rays"], ["rays="], ["=1"], ["rays=1", "rays=2"]):
        with pytest.raises(DiffradError, match="--grid"):
            _sweep.parse_grid(bad)


def test_sweep_runs_cases_on_the_cluster_and_keeps_failures_as_rows(two_workers, tmp_path):
    """Two cases on two workers: one solves (its row has the report's patch count and
    timings), one is refused by solve (--rays 0: exit code 2, the error line in its row)."""
    grid = {"rays": ["16", "0"]}
    fixed = {"no-render": [], "no-cache": [], "max-edge": "1.0"}
    cases = _sweep.solve_cases([str(SCENES / "cornell_box.xml")], str(tmp_path), grid, fixed)
    rows = _sweep.run_cases(cases, two_workers, show_progress=False)
    ok, bad = rows
    assert ok["exit_code"] == 0 and ok["patches"] > 0 and ok["t_form_factors"] > 0
    assert ok["seconds"] > 0 and ok["peak_mb"] > 50  # a whole Python process with Mitsuba
    assert bad["exit_code"] == 2 and "--rays" in bad["error"]
    _sweep.write_table(tmp_path, rows)
    assert (tmp_path / "sweep.csv").read_text().count("\n") == 3
