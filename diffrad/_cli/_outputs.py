"""Outputs written as one set, atomically, under a lock on their folder.

A run writes everything into a staging folder inside ``--out`` (so that renames stay on one
file system), and only when all of it is written does ``OutputSet.commit`` move it into
place: each file by ``os.replace``, each folder (``frames/``, ``maps/``) whole, the stale
outputs of an earlier run removed, ``report.json`` last. The report names its set: a run id
and the SHA-256 of every file. While a commit runs, a marker file says the folder is
incomplete, so a crash mid-commit is seen by the next reader. An exclusive ``flock`` on the
folder serialises runs into it: a second run waits for the first, then asks about
overwriting what the first wrote. A run killed before its commit leaves the folder as it
was; the next run removes the staging folder it left.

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
import uuid

from .._core._atomic import atomic_file
from .._core._errors import DiffradError
from ._common import confirm_overwrite

STAGING_PREFIX = ".diffrad-staging-"
INCOMPLETE = ".diffrad-incomplete"  # present while a commit is under way
REPORT_KEY = "output_set"
FREE_MARGIN = 64 << 20  # bytes left free beyond the estimate (file-system metadata, logs)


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


def check_free_space(folder: str, needed: int, flag: str) -> None:
    """Refuse before the work when ``folder``'s file system has no room for ``needed``
    bytes of outputs (plus a margin)."""
    free = shutil.disk_usage(folder).free
    if free < needed + FREE_MARGIN:
        raise DiffradError(
            f"{flag} {folder}: {free / 2**20:.0f} MB free, the outputs need about "
            f"{(needed + FREE_MARGIN) / 2**20:.0f} MB"
        )


class OutputSet:
    """The outputs of one run in ``folder``, named relative to it.

    ``names`` are the files and folders this run will write (checked against existing ones
    before any work: nothing is replaced without ``overwrite`` or a "y"); ``possible`` every
    name the command can write (with ``overwrite``, those this run does not write are removed
    as stale, as are the files of the set an earlier report names). Use as a context
    manager: entering takes the lock and checks that ``folder`` is writable; ``path(name)``
    is where to write ``name``; ``commit(report)`` puts the set in place. Leaving without a
    commit (an error) removes what was staged and leaves the folder as it was.
    """

    def __init__(self, folder: str, names, *, overwrite: bool, possible=(), flag="--out",
                 report: str = "report.json", staged: bool = True):  # fmt: skip
        self.folder = folder
        self.staged = staged  # False: files are written in place (each atomically), under the
        # lock, the report last; for outputs that refer to each other by relative paths
        self.names = list(dict.fromkeys([*names, report]))
        self.possible = set(possible) | set(self.names)
        self.overwrite = overwrite
        self.flag = flag
        self.report = report
        self.staging: str | None = None
        self._fd: int | None = None
        self._created = False
        self._confirmed: set[str] = set()

    # -- entering: folder, lock, checks ------------------------------------------------
    def __enter__(self) -> OutputSet:
        folder = self.folder
        if os.path.exists(folder) and not os.path.isdir(folder):
            raise DiffradError(f"{self.flag} {folder}: exists and is not a directory")
        try:
            if not os.path.isdir(folder):
                os.makedirs(folder)
                self._created = True
            self._fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as exc:
            raise DiffradError(f"{self.flag} {folder}: cannot create it ({_why(exc)})") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise
            print(f"diffrad: waiting for another run writing to {folder}", file=sys.stderr)
            fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            self._clean_dead_staging()
            asked = [os.path.join(folder, n) for n in self.names]
            confirm_overwrite(asked, self.overwrite)
            self._confirmed = {p for p in asked if os.path.lexists(p)}
            staging = os.path.join(folder, f"{STAGING_PREFIX}{os.getpid()}-{uuid.uuid4().hex}")
            try:
                os.mkdir(staging)
                self.staging = staging
                probe = os.path.join(staging, ".probe")
                with open(probe, "wb") as fh:
                    fh.write(b"0")
                os.remove(probe)
                if not self.staged:
                    _remove(staging)
                    self.staging = None
            except OSError as exc:
                raise DiffradError(f"{self.flag} {folder}: not writable ({_why(exc)})") from None
        except BaseException:
            self._abort()
            raise
        return self

    def _clean_dead_staging(self) -> None:
        """Under the lock no other run stages here: what is staged is a killed run's."""
        for name in os.listdir(self.folder):
            if name.startswith(STAGING_PREFIX):
                _remove(os.path.join(self.folder, name))

    def __exit__(self, kind, exc, tb) -> None:
        staging = self.staging
        self._abort()
        # A write into the staging folder that failed (a full disk, a quota): one line, and
        # the folder keeps the earlier set.
        if isinstance(exc, OSError) and staging and str(exc.filename or "").startswith(staging):
            name = os.path.relpath(exc.filename, staging)
            raise DiffradError(
                f"{self.flag} {self.folder}: writing {name} failed ({_why(exc)})"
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
                self._report_in_place(report, {*staged, self.report}, dump or _dump)
                return report
            with open(os.path.join(self.staging, self.report), "w") as fh:
                (dump or _dump)(report, fh)
            self._move_into_place(staged)
        except OSError as exc:
            raise DiffradError(f"{self.flag} {self.folder}: writing failed ({_why(exc)})") from None
        return report

    def _move_into_place(self, staged: list[str]) -> None:
        folder = self.folder
        unasked = [os.path.join(folder, n) for n in staged]
        confirm_overwrite([p for p in unasked if p not in self._confirmed], self.overwrite)
        marker = os.path.join(folder, INCOMPLETE)
        with open(marker, "w") as fh:
            fh.write(f"{os.getpid()}\n")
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
        if self.overwrite:
            for name in self._stale(set(staged)):
                _remove(os.path.join(folder, name))
        os.replace(os.path.join(self.staging, self.report), os.path.join(folder, self.report))
        os.remove(marker)

    def _report_in_place(self, report: dict, written: set[str], dump) -> None:
        if self.overwrite:
            for name in self._stale(written):
                _remove(os.path.join(self.folder, name))
        with atomic_file(os.path.join(self.folder, self.report)) as tmp, open(tmp, "w") as fh:
            dump(report, fh)

    def _stale(self, written: set[str]) -> set[str]:
        """Outputs of an earlier run that this one did not rewrite: the names the command
        can write, and the top-level entries of the set the earlier report named."""
        stale = {n for n in self.possible if n not in written}
        previous = read_output_set(self.folder, report=self.report, strict=False)
        if previous and isinstance(previous.get("files"), dict):
            named = {str(f).split("/")[0] for f in previous["files"]}
            stale |= {n for n in named if n not in ("", ".", "..") and n == os.path.basename(n)}
            stale -= written
        return {n for n in stale if os.path.lexists(os.path.join(self.folder, n))}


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
        with atomic_file(os.path.join(folder, ".diffrad-probe")) as tmp:
            with open(tmp, "wb") as fh:
                fh.write(b"0")
        os.remove(os.path.join(folder, ".diffrad-probe"))
    except OSError as exc:
        raise DiffradError(f"{flag} {path}: not writable ({_why(exc)})") from None
    check_free_space(folder, needed, flag)
