"""The form-factor cache under faults: an entry that is damaged, unreadable or made from
other inputs is reported in one warning naming it and recomputed, and the fresh entry takes
its place; a cache that cannot be written is reported and the run goes on; temporaries of
dead writers are swept; concurrent writers never mix. The same seed traces the same rays,
so a recomputed F is compared with a clean run's bit for bit; B solved from it to the
solve's rounding (``_assert_same_b``)."""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import shutil
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from diffrad._cli import main
from diffrad._core._atomic import _HOST as HOST
from diffrad._core._atomic import TMP_MARK
from diffrad._formfactors import _cache

ROOT = Path(__file__).resolve().parent.parent
CORNELL = str(ROOT / "scenes" / "cornell_box.xml")
COMMON = ["--max-edge", "0.5", "--quiet", "--no-render", "--json", "--overwrite",
          "--no-error-estimate"]  # fmt: skip
RAYS = 256


def _cli(cache, out, *extra, scene=CORNELL, rays=RAYS):
    """One in-process ``diffrad solve``: (exit code, report, stderr's warning lines, B)."""
    stdout, stderr = io.StringIO(), io.StringIO()
    argv = ["solve", scene, "--out", str(out), "--cache", str(cache), "--rays", str(rays)]
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main([*argv, *COMMON, *extra])
    lines = [ln for ln in stderr.getvalue().splitlines() if ln.strip()]
    if code != 0:
        return code, None, lines, None
    with np.load(Path(out) / "solution.npz") as solution:
        radiosity = solution["radiosity"]
    return code, json.loads(stdout.getvalue()), lines, radiosity


def _entries(cache) -> list[Path]:
    return sorted(p for p in Path(cache).iterdir() if not p.name.startswith("."))


def _arrays(path) -> dict:
    with np.load(path) as data:
        return {name: data[name] for name in data.files}


def _assert_same_b(report, radiosity, clean):
    """B solved from a bit-identical F. Not bit-identical itself: the Dr.Jit solve's parallel
    reductions add in the order threads finish (runs differ by ~1e-9 of max B); the solve's
    tol (1e-6 of max B) bounds that."""
    assert report["groups"].keys() == clean["report"]["groups"].keys()
    scale = np.abs(clean["B"]).max()
    for sid, group in clean["report"]["groups"].items():
        got = np.array(report["groups"][sid]["radiosity"])
        assert np.abs(got - group["radiosity"]).max() <= 1e-6 * scale, sid
    if radiosity is not None:
        assert np.abs(radiosity - clean["B"]).max() <= 1e-6 * scale


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A clean cold run: its report, B, and the one entry it cached (path and arrays)."""
    base = tmp_path_factory.mktemp("clean")
    code, report, lines, radiosity = _cli(base / "cache", base / "out")
    assert code == 0 and not lines and report["form_factors"]["cached"] is False
    (entry,) = _entries(base / "cache")
    return {"report": report, "B": radiosity, "entry": entry, "arrays": _arrays(entry)}


def _assert_like_clean(clean, code, report, radiosity):
    assert code == 0
    assert report["form_factors"]["cached"] is False  # recomputed
    assert report["patches"] == clean["report"]["patches"]
    _assert_same_b(report, radiosity, clean)


def _assert_recovered(clean, tmp_path, cache, lines, reason):
    """One warning naming the entry and why; the entry replaced by the clean run's (the same
    arrays bit for bit), and the next run a quiet cache hit with the same B."""
    entry = Path(cache) / clean["entry"].name
    assert len(lines) == 1, lines
    assert lines[0].startswith("diffrad: warning: ") and str(entry) in lines[0], lines
    assert reason in lines[0], lines
    fresh = _arrays(entry)
    assert fresh.keys() == clean["arrays"].keys()
    for name, array in clean["arrays"].items():
        assert np.array_equal(fresh[name], array), name
    assert [p.name for p in Path(cache).iterdir()] == [entry.name]  # no temporaries left
    code, report, lines, radiosity = _cli(cache, tmp_path / "again")
    assert code == 0 and not lines and report["form_factors"]["cached"] is True
    _assert_same_b(report, radiosity, clean)


# -- damaged entries ------------------------------------------------------------------------


def _flip_in_values(good: bytes) -> bytes:
    """One byte flipped inside values.npy's data (past its header): the zip's CRC fails."""
    info = zipfile.ZipFile(io.BytesIO(good)).getinfo("values.npy")
    name_len, extra_len = struct.unpack(
        "<HH", good[info.header_offset + 26 : info.header_offset + 30]
    )
    at = info.header_offset + 30 + name_len + extra_len + 128 + info.file_size // 2
    bad = bytearray(good)
    bad[at] ^= 0x5A
    return bytes(bad)


def _rewrite(good: bytes, change) -> bytes:
    """A well-formed zip of the entry's arrays as ``change(arrays)`` leaves them."""
    arrays = dict(np.load(io.BytesIO(good)))
    change(arrays)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _tamper(arrays):  # a changed value under the old checksum
    arrays["values"] = arrays["values"].copy()
    arrays["values"][0] += 0.25


def _shorten(arrays):  # a row pointer short of a row, checksum made to match
    arrays["indptr"] = arrays["indptr"][:-1]
    arrays["checksum"] = np.array(_cache._checksum({k: v for k, v in arrays.items()
                                                    if k != "checksum"}))  # fmt: skip


def _unrecorded(arrays):  # an entry as format 6 wrote it: no inputs, no checksum
    del arrays["inputs"], arrays["checksum"]


DAMAGE = {
    "truncated": (lambda good: good[: len(good) // 2], "is unreadable (BadZipFile"),
    "empty": (lambda good: b"", "is unreadable (EOFError"),
    "bad-crc": (_flip_in_values, "is unreadable (BadZipFile: Bad CRC-32"),
    "garbage": (lambda good: np.random.default_rng(7).bytes(4096), "is unreadable"),
    "checksum": (lambda good: _rewrite(good, _tamper), "fails its checksum"),
    "inconsistent": (lambda good: _rewrite(good, _shorten), "has inconsistent arrays"),
    "unrecorded": (lambda good: _rewrite(good, _unrecorded), "records no inputs"),
}


@pytest.mark.parametrize("damage", DAMAGE)
def test_damaged_entry_is_reported_and_recomputed(damage, clean, tmp_path):
    spoil, reason = DAMAGE[damage]
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / clean["entry"].name).write_bytes(spoil(clean["entry"].read_bytes()))
    code, report, lines, radiosity = _cli(cache, tmp_path / "out")
    _assert_like_clean(clean, code, report, radiosity)
    _assert_recovered(clean, tmp_path, cache, lines, reason)


# -- entries of other inputs copied under this run's key ------------------------------------


def _moved_box(tmp_path) -> str:
    """The Cornell box with its small box moved 5 cm: other geometry, the same patches."""
    text = Path(CORNELL).read_text()
    old = '<translate x="0.335" y="-0.7" z="0.38"/>'
    assert text.count(old) == 1
    scene = tmp_path / "moved.xml"
    scene.write_text(text.replace(old, '<translate x="0.385" y="-0.7" z="0.38"/>'))
    return str(scene)


FOREIGN = {
    "patch-count": ({"extra": ["--max-edge", "0.4"]}, "holds form factors of"),
    "geometry": ({"scene": _moved_box}, "was computed for another geometry"),
    "rays": ({"rays": 64}, "other options (rays=64, not 256)"),
}


@pytest.mark.parametrize("other", FOREIGN)
def test_entry_of_other_inputs_is_reported_and_recomputed(other, clean, tmp_path):
    how, reason = FOREIGN[other]
    kwargs = {"rays": how.get("rays", RAYS)}
    if "scene" in how:
        kwargs["scene"] = how["scene"](tmp_path)
    code, report, lines, _ = _cli(tmp_path / "other", tmp_path / "o", *how.get("extra", []),
                                  **kwargs)  # fmt: skip
    assert code == 0 and not lines
    if other == "patch-count":
        assert report["patches"] != clean["report"]["patches"]
    else:  # the same n: only the recorded inputs tell the entries apart
        assert report["patches"] == clean["report"]["patches"]
    (foreign,) = _entries(tmp_path / "other")
    cache = tmp_path / "cache"
    cache.mkdir()
    shutil.copy(foreign, cache / clean["entry"].name)
    code, report, lines, radiosity = _cli(cache, tmp_path / "out")
    _assert_like_clean(clean, code, report, radiosity)
    _assert_recovered(clean, tmp_path, cache, lines, reason)


# -- unreadable entries and unwritable caches -----------------------------------------------


def test_unreadable_entry_is_reported_and_replaced(clean, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    cache.mkdir()
    entry = cache / clean["entry"].name
    shutil.copy(clean["entry"], entry)
    if os.geteuid() == 0:  # root reads through chmod 000: refuse the read as the OS would
        real_open = open

        def refusing_open(path, mode="r", *args, **kwargs):
            if str(path) == str(entry) and "r" in mode:
                raise PermissionError(errno.EACCES, "Permission denied", str(path))
            return real_open(path, mode, *args, **kwargs)

        monkeypatch.setattr(_cache, "open", refusing_open, raising=False)
    else:
        entry.chmod(0)
    code, report, lines, radiosity = _cli(cache, tmp_path / "out")
    monkeypatch.undo()
    _assert_like_clean(clean, code, report, radiosity)
    _assert_recovered(clean, tmp_path, cache, lines, "is unreadable (PermissionError")


def test_folder_in_place_of_entry_is_reported_and_left(clean, tmp_path):
    """A folder where the entry should be: unreadable, and not replaced (nothing is removed
    but temporaries), so each run says so and computes."""
    cache = tmp_path / "cache"
    (cache / clean["entry"].name).mkdir(parents=True)
    code, report, lines, radiosity = _cli(cache, tmp_path / "out")
    _assert_like_clean(clean, code, report, radiosity)
    assert len(lines) == 2, lines
    assert str(cache / clean["entry"].name) in lines[0] and "is unreadable" in lines[0]
    assert f"form-factor cache {cache} cannot be written" in lines[1]
    assert [p.name for p in cache.iterdir()] == [clean["entry"].name]  # no temporary left


def _full_disk(cache, monkeypatch):
    cache.mkdir()

    def savez(file, **arrays):  # some bytes reach the temporary, then the disk is full
        file.write(b"PK\x03\x04" + bytes(1000))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", savez)


def _read_only(cache, monkeypatch):
    if os.geteuid() == 0:
        pytest.skip("root writes into a read-only folder (the 'file' case covers it as root)")
    cache.mkdir()
    cache.chmod(0o555)


UNWRITABLE = {
    "file": (lambda cache, mp: cache.write_text("not a folder"), "FileExistsError"),
    "read-only": (_read_only, "PermissionError"),
    "full-disk": (_full_disk, "No space left on device"),
}


@pytest.mark.parametrize("how", UNWRITABLE)
def test_unwritable_cache_warns_once_and_the_run_goes_on(how, clean, tmp_path, monkeypatch):
    """Two form-factor computations (one refinement round) and one warning naming the
    folder; the first computation's result is the clean run's."""
    make, reason = UNWRITABLE[how]
    cache = tmp_path / "cache"
    make(cache, monkeypatch)
    code, report, lines, _ = _cli(cache, tmp_path / "refined", "--refine", "1")
    assert code == 0 and report["refinement"]["rounds"][0]["split"] > 0
    assert report["form_factors"]["cached"] is False
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"diffrad: warning: form-factor cache {cache} cannot be written (")
    assert reason in lines[0] and lines[0].endswith("): continuing without caching")
    code, report, _, radiosity = _cli(cache, tmp_path / "out")
    _assert_like_clean(clean, code, report, radiosity)
    if cache.is_dir():
        assert list(cache.iterdir()) == []  # a failed write removes its temporary
        cache.chmod(0o755)  # let pytest clean up


# -- temporaries and concurrent writers -----------------------------------------------------


def test_temporaries_of_dead_writers_are_swept(clean, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    shutil.copy(clean["entry"], cache / clean["entry"].name)
    dead = _dead_pid()
    live = subprocess.Popen(["sleep", "60"])
    key = clean["entry"].stem
    try:

        def tmp(host, pid):  # as _core._atomic names a temporary of the entry
            return f".{key}.npz.{host}.{pid}.0a1b2c3d{TMP_MARK}.npz"

        swept = [tmp(HOST, dead)]  # this host's dead writer's
        kept = [tmp(HOST, live.pid), ".notes", f".{key}.notapid.npz",
                tmp("other-host", dead)]  # (another host's process cannot be asked)  # fmt: skip
        for name in swept + kept:
            (cache / name).write_bytes(bytes(1024))
        code, report, lines, radiosity = _cli(cache, tmp_path / "out")
        assert code == 0 and not lines and report["form_factors"]["cached"] is True
        _assert_same_b(report, radiosity, clean)
        assert sorted(p.name for p in cache.iterdir()) == sorted([clean["entry"].name, *kept])
    finally:
        live.kill()
        live.wait()


def _dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    child = subprocess.Popen(["true"])
    child.wait()
    with pytest.raises(ProcessLookupError):
        os.kill(child.pid, 0)
    return child.pid


def test_concurrent_writers_of_one_cold_cache(clean, tmp_path):
    """Four processes, one cold cache: all succeed with the solo run's B, and one whole
    entry (the solo run's, bit for bit) is left, with no temporaries."""
    exe = str(Path(sys.executable).with_name("diffrad"))
    cache = tmp_path / "cache"
    runs = [
        subprocess.Popen(
            [
                exe,
                "solve",
                CORNELL,
                "--out",
                str(tmp_path / f"p{k}"),
                "--cache",
                str(cache),
                "--rays",
                str(RAYS),
                *COMMON,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for k in range(4)
    ]
    results = [(run.communicate(timeout=300), run.returncode) for run in runs]
    for k, ((out, err), code) in enumerate(results):
        assert code == 0 and not err.strip(), err
        report = json.loads(out)
        with np.load(tmp_path / f"p{k}" / "solution.npz") as solution:
            _assert_same_b(report, solution["radiosity"], clean)
    assert [p.name for p in cache.iterdir()] == [clean["entry"].name]
    fresh = _arrays(cache / clean["entry"].name)
    for name, array in clean["arrays"].items():
        assert np.array_equal(fresh[name], array), name
