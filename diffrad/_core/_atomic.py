"""Files written whole or not at all: a temporary beside the target, renamed into place
(``os.replace`` is atomic within a file system), so that a crash, a full disk or a concurrent
writer never leaves a truncated or mixed file under the target's name. Temporaries of
processes that died before their rename are removed by the next writer in that folder."""

from __future__ import annotations

import contextlib
import os
import re
import uuid

from ._errors import DiffradError

TMP_MARK = ".diffrad-tmp"
_TMP_NAME = re.compile(r"^\..*\.(\d+)\.[0-9a-f]{8}" + re.escape(TMP_MARK))


@contextlib.contextmanager
def atomic_file(path: str):
    """Yield a temporary path beside ``path`` (same extension, so writers that go by it
    work); on success it replaces ``path``, on failure it is removed."""
    folder, name = os.path.split(path)
    stem, ext = os.path.splitext(name)
    tmp = os.path.join(folder, f".{stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}{TMP_MARK}{ext}")
    remove_dead_temporaries(folder or ".")
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        raise DiffradError(
            f"{path}: writing failed ({exc.strerror or type(exc).__name__})"
        ) from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's live process
    return True


def remove_dead_temporaries(folder: str) -> None:
    """Remove the temporaries ``atomic_file`` left in ``folder`` for processes that died
    (killed before their rename)."""
    try:
        names = os.listdir(folder)
    except OSError:
        return
    for name in names:
        match = _TMP_NAME.match(name)
        if match and not _alive(int(match.group(1))):
            with contextlib.suppress(OSError):
                os.remove(os.path.join(folder, name))
