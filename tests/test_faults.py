"""Faults in what diffrad writes (issue 31): killed runs, full disks, unwritable folders,
concurrent runs into one folder, damaged solutions and runs too large for the memory. Each
run after a fault must equal a clean run; each folder must hold one run's outputs, as its
report's hashes say."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from diffrad._cli import main
from diffrad._cli._outputs import INCOMPLETE, STAGING_PREFIX

ROOT = Path(__file__).resolve().parent.parent
CORNELL = str(ROOT / "scenes" / "cornell_box.xml")
CLI = [sys.executable, "-m", "diffrad"]
FAST = [
    "--max-edge",
    "0.5",
    "--rays",
    "64",
    "--spp",
    "4",
    "--quiet",
    "--no-cache",
    "--no-error-estimate",
]  # (test_report_names_its_set keeps the estimate)


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code, err, *words):
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for word in words:
        assert word in lines[0], lines[0]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _consistent(folder: Path) -> dict:
    """The folder's report, after checking that every file it names is the one its run
    wrote and that nothing half-written (staging, temporaries, commit marker) is left."""
    report = json.loads((folder / "report.json").read_text())
    files = report["output_set"]["files"]
    for name, digest in files.items():
        assert _sha(folder / name) == digest, name
    left = [p.name for p in folder.iterdir() if p.name.startswith(".")]
    assert left == [], left
    assert not (folder / INCOMPLETE).exists()
    return report


def _per_shape(report: dict) -> dict:
    return {k: v["radiosity"] for k, v in report["groups"].items()}


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A clean solve of the Cornell box at FAST settings (in a subprocess: the same process
    kind as the faulted runs)."""
    out = tmp_path_factory.mktemp("clean") / "run"
    argv = [*CLI, "solve", CORNELL, "--out", str(out), *FAST]
    subprocess.run(argv, check=True, capture_output=True)
    return _consistent(out)


def _assert_same_solution(report: dict, clean: dict) -> None:
    # Deterministic rays (same seed) and a solve to tol 1e-6: per-shape B of two runs agree to
    # the solve's tolerance relative to the largest B (Dr.Jit's parallel sums may reorder
    # float32 additions between runs, so not bit for bit).
    got, want = _per_shape(report), _per_shape(clean)
    assert got.keys() == want.keys()
    scale = max(max(v) for v in want.values())
    for sid in want:
        np.testing.assert_allclose(got[sid], want[sid], rtol=0, atol=1e-6 * scale, err_msg=sid)


def test_report_names_its_set(tmp_path, capsys, clean):
    out = tmp_path / "run"
    with_estimate = [a for a in FAST if a != "--no-error-estimate"]
    assert _run(capsys, "solve", CORNELL, "--out", str(out), *with_estimate)[0] == 0
    report = _consistent(out)
    assert set(report["output_set"]["files"]) == {
        "patches.ply", "solution.npz", "radiosity.exr", "radiosity.png",
        "error_estimate.png", "error_estimate.exr",
    }  # fmt: skip
    _assert_same_solution(report, clean)
    # A file changed after its run is not taken for the run's.
    np.savez(out / "solution.npz", nothing=np.zeros(1))
    code, _, err = _run(capsys, "render", str(out), "--out", str(tmp_path / "v.exr"), "--quiet")
    _one_line_error(code, err, "solution.npz", "report.json")


_KILL_AT = {
    # Each snippet runs the CLI in a child that SIGKILLs itself in the middle of one stage.
    "form_factors": """
        import diffrad._pipeline._run as c
        real = c.compute_form_factors
        def killed(*a, **k):
            real(*a, **k)
            os.kill(os.getpid(), signal.SIGKILL)
        c.compute_form_factors = killed
    """,
    "image_write": """
        import diffrad._core._imageio as io
        def killed(path, rgb):
            with open(path, "wb") as fh:
                fh.write(b"\\x76\\x2f\\x31\\x01" + bytes(1000))  # an EXR's first bytes only
            os.kill(os.getpid(), signal.SIGKILL)
        io.write_exr = killed
    """,
    "commit": """
        import diffrad._cli._outputs as o
        real = os.replace
        def killed(src, dst):
            if dst.endswith("radiosity.exr") and o.STAGING_PREFIX not in dst:  # the commit's
                real(src, dst)
                os.kill(os.getpid(), signal.SIGKILL)
            real(src, dst)
        o.os.replace = killed
    """,
    "cache_write": """
        import diffrad._formfactors._cache as cache
        real = cache.np.savez
        def killed(file, **arrays):  # (the cache hands savez an open file)
            file.write(b"PK\\x03\\x04" + bytes(500))
            file.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        cache.np.savez = killed
    """,
}


def _killed_run(where: str, out: Path, *extra: str) -> None:
    code = (
        "import os, signal, sys\n"
        + textwrap.dedent(_KILL_AT[where])
        + ("from diffrad._cli import main\nsys.exit(main(sys.argv[1:]))\n")
    )
    argv = ["solve", CORNELL, "--out", str(out), *FAST, *extra]
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr


@pytest.mark.parametrize("where", ["form_factors", "image_write"])
def test_a_run_killed_before_its_commit_leaves_the_folder_as_it_was(tmp_path, capsys, clean,
                                                                   where):  # fmt: skip
    out = tmp_path / "run"
    assert _run(capsys, "solve", CORNELL, "--out", str(out), *FAST, "--seed", "1")[0] == 0
    before = {p.name: _sha(p) for p in out.iterdir()}
    _killed_run(where, out, "--overwrite")
    after = {p.name: _sha(p) for p in out.iterdir() if not p.name.startswith(STAGING_PREFIX)}
    assert after == before  # the earlier set, untouched
    assert _consistent_but_staging(out)
    # The next run removes what the killed one staged and equals a clean run.
    assert _run(capsys, "solve", CORNELL, "--out", str(out), *FAST, "--overwrite")[0] == 0
    _assert_same_solution(_consistent(out), clean)


def _consistent_but_staging(folder: Path) -> bool:
    report = json.loads((folder / "report.json").read_text())
    return all(_sha(folder / n) == d for n, d in report["output_set"]["files"].items())


def test_a_run_killed_in_its_commit_is_seen_and_mended(tmp_path, capsys, clean):
    out = tmp_path / "run"
    _killed_run("commit", out)
    assert not (out / "report.json").exists()  # no report claims a half-moved set
    assert (out / INCOMPLETE).exists()
    code, _, err = _run(capsys, "render", str(out), "--out", str(tmp_path / "v.exr"), "--quiet")
    _one_line_error(code, err, "interrupted")
    # The next run asks before replacing what the killed run moved, then mends the folder.
    code, _, err = _run(capsys, "solve", CORNELL, "--out", str(out), *FAST)
    _one_line_error(code, err, "--overwrite")
    assert _run(capsys, "solve", CORNELL, "--out", str(out), *FAST, "--overwrite")[0] == 0
    _assert_same_solution(_consistent(out), clean)


def test_a_run_killed_while_writing_the_cache_poisons_nothing(tmp_path, capsys, clean):
    out, cache = tmp_path / "run", tmp_path / "cache"
    fast = [a for a in FAST if a != "--no-cache"]
    code = (
        "import os, signal, sys\n"
        + textwrap.dedent(_KILL_AT["cache_write"])
        + ("from diffrad._cli import main\nsys.exit(main(sys.argv[1:]))\n")
    )
    argv = ["solve", CORNELL, "--out", str(out), *fast, "--cache", str(cache)]
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert any(p.name.startswith(".") for p in cache.iterdir())  # the dead writer's temporary
    assert not (out / "report.json").exists()
    code, _, err = _run(capsys, "solve", CORNELL, "--out", str(out), *fast, "--cache", str(cache))
    assert code == 0, err
    report = _consistent(out)
    assert report["form_factors"]["cached"] is False
    _assert_same_solution(report, clean)
    assert [p.name for p in cache.iterdir() if p.name.startswith(".")] == []  # swept


def test_a_full_disk_leaves_the_earlier_set(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    assert _run(capsys, "solve", CORNELL, "--out", str(out), *FAST)[0] == 0
    before = {p.name: _sha(p) for p in out.iterdir()}
    import OpenEXR

    class FullDisk(OpenEXR.File):  # OpenEXR's writer on a full disk: part written, then ENOSPC
        def write(self, path):
            with open(path, "wb") as fh:
                fh.write(b"\x76\x2f\x31\x01" + bytes(100))
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)

    monkeypatch.setattr(OpenEXR, "File", FullDisk)
    code, _, err = _run(capsys, "solve", CORNELL, "--out", str(out), *FAST, "--overwrite")
    _one_line_error(code, err, "writing radiosity.exr failed", "No space left on device")
    assert STAGING_PREFIX not in err  # the output is named, not the staging folder
    assert {p.name: _sha(p) for p in out.iterdir()} == before


def test_too_little_room_is_refused_before_the_work(tmp_path, capsys, monkeypatch):
    import diffrad._cli._outputs as outputs

    class Usage:
        free = 10 << 20  # 10 MB: less than the margin alone

    monkeypatch.setattr(outputs.shutil, "disk_usage", lambda path: Usage)
    t = time.perf_counter()
    code, _, err = _run(capsys, "solve", CORNELL, "--out", str(tmp_path / "run"), *FAST)
    _one_line_error(code, err, "--out", "MB free")
    assert not (tmp_path / "run").exists()
    assert time.perf_counter() - t < 60  # (no form factors, no render: a bound, not a timing)


def test_an_unwritable_out_is_refused_before_the_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code, _, err = _run(capsys, "solve", CORNELL, "--out", str(blocker / "run"), *FAST)
    _one_line_error(code, err, "--out")
    code, _, err = _run(capsys, "render", str(tmp_path), "--out", str(blocker / "v.exr"))
    _one_line_error(code, err, "--out")
    if os.geteuid() != 0:  # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        code, _, err = _run(capsys, "solve", CORNELL, "--out", str(ro), *FAST)
        _one_line_error(code, err, "--out", "not writable")


def test_overwrite_removes_stale_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    assert _run(capsys, "solve", CORNELL, "--out", str(out), *FAST, "--frames", "2")[0] == 0
    assert (out / "frames").is_dir() and any((out / "frames").iterdir())
    assert (out / "radiosity.exr").is_file()
    (out / "notes.txt").write_text("mine")  # a user's own file is not an output: it stays,
    (out / "frames" / "mine.txt").write_text("mine")  # in an output folder too
    (out / "radiosity.png").write_bytes(b"edited")  # and an output changed since its run
    # --overwrite --no-render: the earlier images and frames are stale and go
    args = ["solve", CORNELL, "--out", str(out), *FAST, "--no-render", "--overwrite"]
    assert _run(capsys, *args)[0] == 0
    names = {p.name for p in out.iterdir()}
    assert names == {"report.json", "patches.ply", "solution.npz", "notes.txt", "frames",
                     "radiosity.png"}  # fmt: skip
    assert [p.name for p in (out / "frames").iterdir()] == ["mine.txt"]
    assert (out / "radiosity.png").read_bytes() == b"edited"
    assert (out / "notes.txt").read_text() == "mine"
    assert _consistent_but_staging(out)


def test_frames_are_not_replaced_without_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    frames = out / "frames"
    frames.mkdir(parents=True)
    (frames / "mine.png").write_bytes(b"a user's frame")
    code, _, err = _run(capsys, "solve", CORNELL, "--out", str(out), *FAST, "--frames", "2")
    _one_line_error(code, err, "frames", "--overwrite")
    assert [p.name for p in frames.iterdir()] == ["mine.png"]
    assert {p.name for p in out.iterdir()} == {"frames"}  # nothing else was written either


def test_a_damaged_solution_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "run"
    assert _run(capsys, "solve", CORNELL, "--out", str(out), *FAST, "--no-render")[0] == 0
    data = (out / "solution.npz").read_bytes()
    lone = tmp_path / "lone"
    lone.mkdir()
    for damaged in (data[: len(data) // 2], b"", b"garbage" * 10):
        (lone / "solution.npz").write_bytes(damaged)
        code, _, err = _run(capsys, "render", str(lone), "--out", str(tmp_path / "v.exr"))
        _one_line_error(code, err, "solution.npz")


def _solve_proc(out: Path, *extra: str) -> subprocess.Popen:
    argv = [*CLI, "solve", CORNELL, "--out", str(out), *FAST, *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


SLOW_20 = pytest.param(20, id="20x", marks=pytest.mark.slow)


@pytest.mark.parametrize("repeats", [pytest.param(2, id="2x"), SLOW_20])
def test_concurrent_overwrite_runs_into_one_folder(tmp_path, clean, repeats):
    for k in range(repeats):
        out = tmp_path / f"run{k}"
        procs = [_solve_proc(out, "--overwrite") for _ in range(2)]
        for p in procs:
            _, err = p.communicate(timeout=300)
            assert p.returncode == 0, err
        _assert_same_solution(_consistent(out), clean)


def test_a_run_too_large_for_the_memory_is_refused_first(tmp_path, capsys):
    t = time.perf_counter()
    code, _, err = _run(capsys, "solve", CORNELL, "--out", str(tmp_path / "run"),
                        "--max-edge", "1e-3", "--quiet")  # fmt: skip
    # 220,200,960 patches (midpoint subdivision of the box's quads: exact), each at least
    # PER_PATCH_BYTES: far beyond this machine's memory whatever the rays.
    _one_line_error(code, err, "--max-edge 0.001", "220,200,960 patches", "GB")
    assert time.perf_counter() - t < 30  # refused before subdividing (which took minutes)
    assert not (tmp_path / "run").exists()


def test_the_estimate_counts_the_patches_exactly(tmp_path):
    out = tmp_path / "run"
    argv = ["solve", CORNELL, "--out", str(out), "--max-edge", "0.2", "--rays", "32",
            "--no-render", "--quiet", "--no-cache"]  # fmt: skip
    subprocess.run([*CLI, *argv], check=True, capture_output=True)
    report = json.loads((out / "report.json").read_text())
    assert report["memory"]["patches_estimated"] == report["patches"]
    assert report["memory"]["rays_estimated"] == 32
    # The memory model bounds the peak from above where it was fitted (the Cornell box; a
    # process of its own, so the peak is this run's alone).
    assert report["memory"]["peak_bytes"] <= report["memory"]["peak_bytes_estimated"]


def test_reference_and_compare_check_their_outputs_before_the_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    t = time.perf_counter()
    code, _, err = _run(capsys, "reference", CORNELL, "--spp", "100000", "--quiet",
                        "--out", str(blocker / "ref.exr"))  # fmt: skip
    _one_line_error(code, err, "--out")
    assert time.perf_counter() - t < 60  # refused before 100,000 spp of path tracing
    image = tmp_path / "a.exr"
    from diffrad._core._imageio import write_exr

    write_exr(str(image), np.ones((4, 4, 3), np.float32))
    code, _, err = _run(capsys, "compare", str(image), str(image),
                        "--error-image", str(blocker / "e.png"))  # fmt: skip
    _one_line_error(code, err, "--error-image")


def test_the_ray_budget_says_when_it_cuts_the_rays():
    """The command line's step (``apply_budget``) warns as the library does, naming the
    setting (``rays``; the CLI's warning shows the flag: ``test_settings``)."""
    from types import SimpleNamespace

    from diffrad._cli._common import MIN_RAYS, RAY_BUDGET, apply_budget
    from diffrad._pipeline._presets import quality

    preset = quality("medium").rays_for(0)
    many = SimpleNamespace(n=RAY_BUDGET // MIN_RAYS)  # the budget leaves MIN_RAYS per patch
    args = SimpleNamespace(rays=None, quality="medium", final_gather=0, light_samples=0)
    with pytest.warns(UserWarning, match=f"rays: {MIN_RAYS} per patch, not .* {preset}"):
        apply_budget(args, many)
    assert args.rays == MIN_RAYS
    few = SimpleNamespace(n=RAY_BUDGET // preset)  # within the budget: nothing to say
    args = SimpleNamespace(rays=None, quality="medium", final_gather=0, light_samples=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        apply_budget(args, few)
    assert args.rays == preset
