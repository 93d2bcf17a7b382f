"""Files written whole or not at all: a temporary beside the target, renamed into place
(``os.replace`` is atomic within a file system), so that a crash, a full disk or a concurrent
writer never leaves a truncated or mixed file under the target's name. Temporaries name
their host and process; those of this host's processes that died before their rename are
removed by the next writer in that folder (another host's, on a shared file system, are left:
their process cannot be asked)."""

from __future__ import annotations

import contextlib
import os
import re
import socket
import uuid

from ._errors import DiffradError

TMP_MARK = ".diffrad-tmp"
_HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:32] or "host"
_TMP_NAME = re.compile(r"^\..*\.([A-Za-z0-9-]+)\.(\d+)\.[0-9a-f]{8}" + re.escape(TMP_MARK))


class WriteError(DiffradError):
    """Writing ``path`` failed for ``reason`` (a full disk, a quota, permissions)."""

    def __init__(self, path: str, reason: str):
        super().__init__(f"{path}: writing failed ({reason})")
        self.path, self.reason = path, reason


def temporary_name(path: str, ext: str = "") -> str:
    """A temporary beside ``path``, unique to this host, process and call."""
    folder, name = os.path.split(path)
    return os.path.join(folder, f".{name}.{_HOST}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
                                f"{TMP_MARK}{ext}")  # fmt: skip


@contextlib.contextmanager
def atomic_file(path: str):
    """Yield a temporary path beside ``path`` (with its extension, so writers that go by it
    work); on success it replaces ``path``, on failure it is removed (an ``OSError`` becomes
    a ``WriteError`` naming ``path``)."""
    tmp = temporary_name(path, os.path.splitext(path)[1])
    remove_dead_temporaries(os.path.dirname(path) or ".")
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        raise WriteError(path, exc.strerror or type(exc).__name__) from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def alive(pid: int) -> bool:
    """Whether process ``pid`` of this host runs."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's live process
    return True


def remove_dead_temporaries(folder: str) -> None:
    """Remove the temporaries ``atomic_file`` left in ``folder`` for this host's processes
    that died (killed before their rename)."""
    try:
        names = os.listdir(folder)
    except OSError:
        return
    for name in names:
        match = _TMP_NAME.match(name)
        if match and match.group(1) == _HOST and not alive(int(match.group(2))):
            with contextlib.suppress(OSError):
                os.remove(os.path.join(folder, name))
