"""Outputs written as one set, atomically, under a lock on their folder.

A run writes everything into a staging folder inside ``--out`` (so that renames stay on one
file system), and only when all of it is written does ``OutputSet.commit`` move it into
place: each file by ``os.replace``, each folder (``frames/``) whole, the stale outputs of an
earlier run removed, ``report.json`` last. The report names its set: a run id and the SHA-256
of every file. While a commit runs, a marker file says the folder is incomplete, so a crash
mid-commit is seen by the next reader. An exclusive ``flock`` on the folder serialises runs
into it: a second run waits for the first, then asks about overwriting what the first wrote;
readers (``diffrad render``) take it shared. A run killed before its commit leaves the folder
as it was; the next run removes the staging folder it left.

Stale outputs are the files the earlier report names that are still as that run wrote them
(same SHA-256) and that this run does not write, and the folders they leave empty: nothing
that diffrad did not write, or that was changed since, is removed.

Single files (``diffrad render``, ``reference``, ``compare --error-image``) are written
through ``atomic_file``: a temporary beside the file, renamed into place.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
import uuid

from .._core._atomic import WriteError, atomic_file
from .._core._errors import DiffradError
from ._common import confirm_overwrite

STAGING_PREFIX = ".diffrad-staging-"
INCOMPLETE = ".diffrad-incomplete"  # present while a set is being written in place
REPORT_KEY = "output_set"
FREE_MARGIN = 64 << 20  # bytes left free beyond the estimate (file-system metadata, logs)
IMAGE_BYTES_PER_PIXEL = 3 * 4 + 3  # a float32 RGB EXR and an 8-bit PNG, uncompressed


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _remove(path: str) -> None:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    elif os.path.lexists(path):
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)


def image_bytes(width: int, height: int) -> int:
    """Room an image's EXR and PNG take at most (uncompressed)."""
    return int(width) * int(height) * IMAGE_BYTES_PER_PIXEL


def check_free_space(folder: str, needed: int, flag: str) -> None:
    """Refuse before the work when ``folder``'s file system has no room for ``needed``
    bytes of outputs (plus a margin)."""
    free = shutil.disk_usage(folder).free
    if free < needed + FREE_MARGIN:
        raise DiffradError(
            f"{flag} {folder}: {free / 2**20:.0f} MB free, the outputs need about "
            f"{(needed + FREE_MARGIN) / 2**20:.0f} MB"
        )


def _open_locked(folder: str, flag: str, *, shared: bool = False) -> int:
    """A descriptor of ``folder`` holding its flock; waits (saying so) while another run
    holds it, and opens again where the folder was replaced meanwhile (a failed run that
    made it removes it empty)."""
    for _ in range(100):
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
        mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                os.close(fd)
                raise
            print(f"diffrad: waiting for another run writing to {folder}", file=sys.stderr)
            fcntl.flock(fd, mode)
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(folder))
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as exc:
            raise DiffradError(f"{flag} {folder}: cannot create it ({_why(exc)})") from None
    raise DiffradError(f"{flag} {folder}: replaced again and again while waiting for it")


@contextlib.contextmanager
def reading(folder: str):
    """Hold ``folder``'s lock shared while its outputs are read (no commit moves them)."""
    fd = _open_locked(folder, "--out", shared=True)
    try:
        yield
    finally:
        os.close(fd)


class OutputSet:
    """The outputs of one run in ``folder``, named relative to it.

    ``names`` are the files and folders this run will write (checked against existing ones
    before any work: nothing is replaced without ``overwrite`` or a "y"); ``possible`` every
    top-level name the command can write (a staged run writes no other). Use as a context
    manager: entering takes the lock and checks that ``folder`` is writable; ``path(name)``
    is where to write ``name``; ``commit(report)`` puts the set in place. Leaving without a
    commit (an error) removes what was staged and leaves the folder as it was.
    ``staged=False`` writes in place (each file atomically) under the lock and the marker,
    the report last: for outputs that refer to each other by relative paths (``fit``).
    """

    def __init__(self, folder: str, names, *, overwrite: bool, possible=(), flag="--out",
                 report: str = "report.json", staged: bool = True):  # fmt: skip
        self.folder = folder
        self.names = list(dict.fromkeys([*names, report]))
        self.possible = set(possible) | {n.split("/")[0] for n in self.names}
        self.overwrite = overwrite
        self.flag = flag
        self.report = report
        self.staged = staged
        self.staging: str | None = None
        self._fd: int | None = None
        self._created = False
        self._confirmed: set[str] = set()
        self._previous: dict = {}  # the earlier set's files: {relative name: sha256}
        self._started = time.time()

    # -- entering: folder, lock, checks ------------------------------------------------
    def __enter__(self) -> OutputSet:
        folder = self.folder
        if os.path.exists(folder) and not os.path.isdir(folder):
            raise DiffradError(f"{self.flag} {folder}: exists and is not a directory")
        try:
            try:
                os.makedirs(folder)
                self._created = True
            except FileExistsError:
                pass
            self._fd = _open_locked(folder, self.flag)
        except OSError as exc:
            raise DiffradError(f"{self.flag} {folder}: cannot create it ({_why(exc)})") from None
        try:
            self._clean_dead_staging()
            asked = [os.path.join(folder, n) for n in self.names]
            confirm_overwrite(asked, self.overwrite)
            self._confirmed = {p for p in asked if os.path.lexists(p)}
            previous = read_output_set(folder, report=self.report, strict=False) or {}
            files = previous.get("files")
            self._previous = files if isinstance(files, dict) else {}
            staging = os.path.join(folder, f"{STAGING_PREFIX}{os.getpid()}-{uuid.uuid4().hex}")
            try:
                os.mkdir(staging)
                self.staging = staging
                with tempfile.TemporaryFile(dir=staging) as fh:  # the folder takes files
                    fh.write(b"0")
                if not self.staged:
                    _remove(staging)
                    self.staging = None
                    self._mark_incomplete()  # in place: a crash leaves it marked
            except OSError as exc:
                raise DiffradError(f"{self.flag} {folder}: not writable ({_why(exc)})") from None
        except BaseException:
            self._abort()
            raise
        return self

    def _touched(self) -> bool:
        """Whether an output of this run (in place) was written since it started."""
        for name in self.names:
            path = os.path.join(self.folder, name)
            with contextlib.suppress(OSError):
                if os.path.getmtime(path) >= self._started:
                    return True
        return False

    def _mark_incomplete(self) -> None:
        with open(os.path.join(self.folder, INCOMPLETE), "w") as fh:
            fh.write(f"{os.getpid()}\n")

    def _clean_dead_staging(self) -> None:
        """Under the lock no other run stages here: what is staged is a killed run's."""
        for name in os.listdir(self.folder):
            if name.startswith(STAGING_PREFIX):
                _remove(os.path.join(self.folder, name))

    def __exit__(self, kind, exc, tb) -> None:
        staging = self.staging
        if exc is not None and not self.staged and self._fd is not None and not self._touched():
            with contextlib.suppress(OSError):  # failed before writing: the set is as it was
                os.remove(os.path.join(self.folder, INCOMPLETE))
        self._abort()
        # A write into the staging folder that failed (a full disk, a quota): one line naming
        # the output, and the folder keeps the earlier set.
        if isinstance(exc, WriteError) and staging and exc.path.startswith(staging):
            name = os.path.relpath(exc.path, staging)
            raise DiffradError(
                f"{self.flag} {self.folder}: writing {name} failed ({exc.reason})"
            ) from None

    def _abort(self) -> None:
        if self.staging is not None:
            _remove(self.staging)
            self.staging = None
        if self._fd is not None:
            if self._created and not os.listdir(self.folder):
                with contextlib.suppress(OSError):
                    os.rmdir(self.folder)  # leave no empty folder behind a failed run
            os.close(self._fd)  # releases the lock
            self._fd = None

    # -- writing -------------------------------------------------------------------------
    def path(self, name: str) -> str:
        """Where to write ``name`` (relative to the folder) during the run."""
        assert self._fd is not None, "OutputSet used outside its with-block"
        root = self.staging if self.staged else self.folder
        path = os.path.join(root, name)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        return path

    def final(self, name: str) -> str:
        """Where ``name`` will be once committed."""
        return os.path.join(self.folder, name)

    def check_free_space(self, needed: int) -> None:
        check_free_space(self.folder, needed, self.flag)

    def commit(self, report: dict, *, dump=None) -> dict:
        """Write ``report`` (with the set's id and file hashes under ``output_set``) and move
        the set into place, report last; returns the report as written."""
        assert self._fd is not None
        root = self.staging if self.staged else self.folder
        if self.staged:
            staged = sorted(os.listdir(root))
            extra = [n for n in staged if n not in self.possible]
            assert not extra, f"outputs {extra} written but not declared"
        else:
            staged = sorted({n.split("/")[0] for n in self.names if n != self.report})
            staged = [n for n in staged if os.path.lexists(os.path.join(root, n))]
        files = {}
        for name in staged:
            top = os.path.join(root, name)
            if os.path.isdir(top):
                for under, _, leaves in os.walk(top):
                    for leaf in sorted(leaves):
                        full = os.path.join(under, leaf)
                        files[os.path.relpath(full, root)] = sha256_file(full)
            else:
                files[name] = sha256_file(top)
        report = {**report, REPORT_KEY: {"id": uuid.uuid4().hex, "files": files}}
        try:
            if not self.staged:
                self._report_in_place(report, set(files), dump or _dump)
                return report
            with open(os.path.join(self.staging, self.report), "w") as fh:
                (dump or _dump)(report, fh)
            self._move_into_place(staged, set(files))
        except OSError as exc:
            raise DiffradError(f"{self.flag} {self.folder}: writing failed ({_why(exc)})") from None
        return report

    def _move_into_place(self, staged: list[str], written: set[str]) -> None:
        folder = self.folder
        unasked = [os.path.join(folder, n) for n in staged]
        confirm_overwrite([p for p in unasked if p not in self._confirmed], self.overwrite)
        self._mark_incomplete()
        _remove(os.path.join(folder, self.report))  # no report claims a half-moved set
        for name in staged:
            if name == self.report:
                continue
            source, target = os.path.join(self.staging, name), os.path.join(folder, name)
            if os.path.isdir(source):
                _remove(target)
                os.rename(source, target)
            else:
                if os.path.isdir(target):
                    _remove(target)
                os.replace(source, target)
        self._remove_stale(written)
        os.replace(os.path.join(self.staging, self.report), os.path.join(folder, self.report))
        os.remove(os.path.join(folder, INCOMPLETE))

    def _report_in_place(self, report: dict, written: set[str], dump) -> None:
        self._remove_stale(written)
        with atomic_file(os.path.join(self.folder, self.report)) as tmp, open(tmp, "w") as fh:
            dump(report, fh)
        os.remove(os.path.join(self.folder, INCOMPLETE))

    def _remove_stale(self, written: set[str]) -> None:
        """With ``overwrite``: the earlier set's files that this run did not write and that
        are still as that run wrote them, then the folders they leave empty."""
        if not self.overwrite:
            return
        root = os.path.realpath(self.folder)
        emptied = set()
        for name, digest in self._previous.items():
            path = os.path.realpath(os.path.join(self.folder, str(name)))
            inside = os.path.commonpath([root, path]) == root and path != root
            if name in written or not inside or not os.path.isfile(path):
                continue
            if sha256_file(path) == digest:
                os.remove(path)
                emptied.add(os.path.dirname(path))
        for folder in sorted(emptied, key=len, reverse=True):
            while folder != root and os.path.isdir(folder) and not os.listdir(folder):
                os.rmdir(folder)
                folder = os.path.dirname(folder)


def _dump(report: dict, fh) -> None:
    json.dump(report, fh, indent=2)


def read_output_set(folder: str, *, report: str = "report.json", strict: bool = True):
    """The ``output_set`` of ``folder``'s report (None for a report from before sets, or no
    report). ``strict``: an interrupted commit or a report that is not JSON is an error."""
    if strict and os.path.exists(os.path.join(folder, INCOMPLETE)):
        raise DiffradError(
            f"{folder}: a run was interrupted while writing its outputs; solve again"
        )
    try:
        with open(os.path.join(folder, report)) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        if strict:
            raise DiffradError(f"{os.path.join(folder, report)}: unreadable ({exc})") from None
        return None
    value = data.get(REPORT_KEY) if isinstance(data, dict) else None
    return value if isinstance(value, dict) else None


def check_member(folder: str, name: str) -> None:
    """Refuse ``folder/name`` when the folder's report names a set it does not belong to
    (a file changed after its run, or left by another)."""
    outputs = read_output_set(folder)
    if outputs is None:
        return
    want = outputs.get("files", {}).get(name)
    path = os.path.join(folder, name)
    if want is None or not os.path.isfile(path) or sha256_file(path) != want:
        raise DiffradError(
            f"{path}: not the file its report.json names (changed or left by another run); "
            "solve again"
        )


def check_writable_file(path: str, flag: str, needed: int = 0) -> None:
    """Before the work: ``path``'s folder exists or can be made, takes a file, and has
    room for ``needed`` bytes."""
    folder = os.path.dirname(path) or "."
    if os.path.isdir(path):
        raise DiffradError(f"{flag} {path}: is a directory")
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder) as fh:
            fh.write(b"0")
    except OSError as exc:
        raise DiffradError(f"{flag} {path}: not writable ({_why(exc)})") from None
    check_free_space(folder, needed, flag)
