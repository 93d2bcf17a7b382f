"""The fits' batched solves on a Dask cluster (``_inverse._distributed``): each column solved
on a worker meets the in-process solver's stopping rule, and so lies within the bound that
rule gives of the in-process column; small calls stay in this process; F goes to each
worker once; a worker killed mid-call has its block recomputed; ``diffrad fit --workers``
and ``--scheduler`` (the flags of ``solve``).

Not bit for bit: Dr.Jit's parallel scatter-add makes two in-process solves of one batch
differ by rounding already (module docstring of ``_inverse._distributed``). The bound: where
both solutions x, y of A x = b meet max|b - A x| <= tol max|b| (per column and channel),
|x - y|_inf <= ||A^-1||_inf (|b - A x|_inf + |b - A y|_inf) <= 2 tol ||A^-1||_inf max|b|,
plus the rounding of the residual each solver computed (``_slack``).

The clusters are local worker processes (``LocalCluster``), started and stopped here."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import howell
import numpy as np
import pytest
import scipy.sparse as sp

import diffrad
from diffrad._cli import main
from diffrad._core._cluster import cluster_client
from diffrad._core._errors import DiffradError
from diffrad._core._imageio import write_exr
from diffrad._inverse import _distributed
from diffrad._inverse._distributed import SolveCluster, column_edges, solves_on_cluster
from diffrad._inverse._fit import fit_problem
from diffrad._inverse._model import Solves

TOL = 1e-10  # the fits' float64 solve tolerance (DEFAULT_SOLVE_TOL's order)
MAX_EDGE = 0.5  # 840 patches of the small Cornell box: A^-1 dense in a second
U = 2.0**-53  # float64 unit roundoff


@pytest.fixture(scope="module")
def small(tmp_path_factory, cornell_path):
    path = tmp_path_factory.mktemp("distributed_fit") / "cornell_32.xml"
    path.write_text(howell.small_cornell_xml(cornell_path, spp=4))
    return str(path)


@pytest.fixture(scope="module")
def problem(small):
    return fit_problem(diffrad.load_scene(small), max_edge=MAX_EDGE, rays=128)


def _system(ff, rho_c, c, transpose):
    """A = I - diag(rho_c) F_c (or its transpose), dense, and |diag(rho_c)| |F_c| (dense)."""
    F = sp.csr_matrix((ff.channel(c), ff.indices, ff.indptr), shape=(ff.n, ff.n)).toarray()
    RF = rho_c[:, None] * F
    A = np.eye(ff.n) - RF
    return (A.T, np.abs(RF).T) if transpose else (A, np.abs(RF))


def _slack(absRF, b, x, nnz_row):
    """A bound on the rounding of a computed residual b - A x (either solver's): gamma_m
    (|b| + |x| + |rho F| |x|), m the terms of a row's sum (its entries, x and b)."""
    m = nnz_row + 2
    gamma = m * U / (1 - m * U)
    return gamma * np.max(np.abs(b) + np.abs(x) + absRF @ np.abs(x))


def _check_columns(ff, rhs, rho, here, there, transpose):
    """Each column of ``there`` meets the stopping rule (recomputed here), and lies within
    the rule's bound of ``here``'s column (module docstring)."""
    nnz_row = int(np.diff(ff.indptr).max())
    systems = {}
    for j in range(rhs.shape[0]):
        r = rho[j] if rho.ndim == 3 else rho
        for c in range(3):
            key = (r[:, c].tobytes(), c)
            if key not in systems:
                A, absRF = _system(ff, r[:, c], c, transpose)
                systems[key] = (A, absRF, np.abs(np.linalg.inv(A)).sum(axis=1).max())
            A, absRF, inv_norm = systems[key]
            b, x, y = rhs[j, :, c], there[j, :, c], here[j, :, c]
            slack = max(_slack(absRF, b, x, nnz_row), _slack(absRF, b, y, nnz_row))
            scale = np.abs(b).max()
            # the rule as the worker's solver applied it, up to both residuals' rounding
            assert np.abs(b - A @ x).max() <= TOL * scale + 2 * slack, (j, c)
            bound = 2 * inv_norm * (TOL * scale + slack)
            assert np.abs(x - y).max() <= bound, (j, c, np.abs(x - y).max(), bound)


def _workers_builds(client):
    return client.run(lambda: _distributed._BUILDS[0])


@pytest.mark.parametrize("transpose", [False, True])
@pytest.mark.parametrize("per_column", [False, True])
def test_columns_on_two_workers_meet_the_in_process_rule(two_workers, problem, transpose,
                                                         per_column):  # fmt: skip
    """40 right-hand sides in 6 blocks on 2 workers against one in-process batch: primal
    and adjoint, rho shared or per column (two values) with a warm start."""
    ff, patches = problem.form_factors, problem.patches
    rng = np.random.default_rng(1)
    k = 40
    rhs = rng.random((k, ff.n, 3)) * (rng.random((k, 1, 1)) < 0.9)  # (some columns zero)
    rho, x0 = patches.reflectance, None
    if per_column:
        rho = np.stack([rho if j % 2 else 0.8 * rho for j in range(k)])
        x0 = rhs * 1.5
    solves = Solves(ff, tol=TOL)
    here = solves(rhs, rho, transpose=transpose, x0=x0)
    cluster = SolveCluster(two_workers, block_columns=7)
    with solves_on_cluster(cluster):
        there = solves(rhs, rho, transpose=transpose, x0=x0)
    ((call,),) = [cluster.calls]
    assert (call.columns, call.blocks, len(call.block_seconds)) == (k, 6, 6)
    assert call.returned_bytes == rhs.nbytes
    stats = solves.stats[-1]  # one call, one SolveStats, as in-process
    assert (solves.solves, stats.batch, stats.converged) == (2, k, True)
    assert stats.transpose == transpose
    assert not np.any(there[~rhs.any(axis=(1, 2))])  # a zero column's solution is zero
    _check_columns(ff, rhs, rho, here, there, transpose)


def test_small_calls_stay_here_and_F_goes_to_each_worker_once(two_workers, problem):
    ff, rho = problem.form_factors, problem.patches.reflectance
    rng = np.random.default_rng(2)
    solves = Solves(ff, tol=TOL)
    before = _workers_builds(two_workers)
    cluster = SolveCluster(two_workers, min_columns=8)
    with solves_on_cluster(cluster):
        solves(rng.random((7, ff.n, 3)), rho)  # below min_columns
        solves(rng.random((ff.n, 3)), rho)  # one system, (n, 3)
        assert cluster.calls == [] and cluster.shipped_bytes == 0
        solves(rng.random((8, ff.n, 3)), rho)
        shipped = cluster.shipped_bytes
        solves(rng.random((9, ff.n, 3)), rho, transpose=True)
    assert len(cluster.calls) == 2 and cluster.shipped_bytes == shipped > ff.values.nbytes
    after = _workers_builds(two_workers)
    assert {w: after[w] - before[w] for w in after} == dict.fromkeys(after, 1)
    assert cluster._held == {}  # released on exit
    assert solves.solves == 4


def test_column_edges_and_options():
    assert column_edges(40, 2, None) == [0, 10, 20, 30, 40]
    assert column_edges(3, 4, None) == [0, 1, 2, 3]
    assert column_edges(40, 2, 7) == [0, 7, 14, 21, 28, 35, 40]
    with pytest.raises(DiffradError, match="min_columns=0"):
        SolveCluster(None, min_columns=0)
    with pytest.raises(DiffradError, match="block_columns=True"):
        SolveCluster(None, block_columns=True)
    with pytest.raises(DiffradError, match="cluster=.*SolveCluster"):
        with solves_on_cluster("tcp://x:1"):
            pass


@pytest.mark.slow  # ~20 s, most of it the cluster's start (load 8)
def test_a_killed_worker_has_its_block_recomputed(problem):
    """A worker killed (SIGKILL) while it solves a block: the scheduler runs that block
    again on the other worker (or the restarted one) and every column meets the rule."""
    ff, rho = problem.form_factors, problem.patches.reflectance
    rhs = np.random.default_rng(3).random((48, ff.n, 3))
    solves = Solves(ff, tol=TOL)
    here = solves(rhs, rho)
    killed = []
    with cluster_client(workers=2) as client:
        client.wait_for_workers(2, timeout=60)
        stop = threading.Event()

        def kill_one():
            while not stop.is_set() and not killed:
                busy = [a for a, keys in client.processing().items()
                        if any(str(key).startswith("diffrad-solve") for key in keys)]  # fmt: skip
                if busy:
                    pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                time.sleep(0.005)

        killer = threading.Thread(target=kill_one)
        killer.start()
        try:
            cluster = SolveCluster(client, block_columns=2)  # 24 blocks
            with solves_on_cluster(cluster):
                there = solves(rhs, rho)
        finally:
            stop.set()
            killer.join()
    assert len(killed) == 1, "no worker held a block while the call ran"
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)
    assert solves.stats[-1].converged and solves.stats[-1].batch == 48
    _check_columns(ff, rhs, rho, here, there, transpose=False)


# ---------------------------------------------------------------------------------------------
# The command line


@pytest.fixture(scope="module")
def target(small, problem, tmp_path_factory):
    solves = Solves(problem.form_factors, tol=TOL)
    B = solves(problem.patches.source, problem.patches.reflectance)
    path = tmp_path_factory.mktemp("distributed_fit_cli") / "target.exr"
    write_exr(str(path), problem.cameras[0].image(B).astype(np.float32))
    return str(path)


def _fit(capsys, small, target, out, *extra):
    argv = ["fit", small, "--target", target, "--fit", "emission-map:ceiling@6x6",
            "--fit", "emission:light", "--prior", "none", "--emitter-columns", "rays",
            "--max-edge", MAX_EDGE, "--rays", 128, "--out", out, "--quiet", *extra]  # fmt: skip
    code = main([str(a) for a in argv])
    _, err = capsys.readouterr()
    return code, err


def test_cli_fit_on_a_running_cluster(capsys, monkeypatch, two_workers, small, target, tmp_path):
    """--scheduler: the explicit Jacobian's columns (36 cells and the light) go to the
    cluster; without a flag the fit writes no cluster entry."""
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    code, err = _fit(capsys, small, target, tmp_path / "here")
    assert code == 0, err
    here = json.loads((tmp_path / "here" / "fit.json").read_text())
    assert "cluster" not in here
    address = two_workers.scheduler.address
    code, err = _fit(capsys, small, target, tmp_path / "there", "--scheduler", address)
    assert code == 0, err
    there = json.loads((tmp_path / "there" / "fit.json").read_text())
    c = there["cluster"]
    assert c["workers"] == 2 and c["calls"] >= 1 and c["columns"] >= 32, c
    assert c["shipped_bytes"] > 0 and c["sent_bytes"] > c["returned_bytes"] > 0, c
    assert there["unknowns"] == here["unknowns"] and there["solves"] == here["solves"]


def test_cli_cluster_errors_name_the_flags(capsys, two_workers, small, target, tmp_path):
    code, err = _fit(capsys, small, target, tmp_path / "a", "--workers", 2, "--scheduler",
                     "tcp://127.0.0.1:1")  # fmt: skip
    assert code == 2 and "--workers and --scheduler" in err and "Traceback" not in err
    code, err = _fit(capsys, small, target, tmp_path / "b", "--scheduler",
                     two_workers.scheduler.address, "--form-factors", "hierarchical")  # fmt: skip
    assert code == 2 and "--scheduler:" in err and "hierarchical" in err, err
    assert len(err.strip().splitlines()) == 1, err
