"""The form-factor cache. Form factors depend on geometry alone: they are cached under a key
made from the patch geometry and the method's settings, so a run that changes only emission
or reflectance re-solves without recomputing them.

An entry proves what it is: it records the inputs its key was made from (the whole geometry
hash, method, options, format, patch count) and a checksum of its arrays. An entry that is
unreadable, damaged or made from other inputs (a file copied under another key, a key
collision) is not trusted: it is reported in one warning and recomputed, and the fresh
result replaces it. A cache that cannot be written is reported once and left alone."""

from __future__ import annotations

import hashlib
import json
import os
import warnings

import numpy as np

from .._core._atomic import WriteError, atomic_file, remove_dead_temporaries
from .._patches._mesh import Patches
from ._hierarchy import LinkedFormFactors
from ._matrix import FormFactors
from ._specular import COATING_BOUNCES

# Part of every key: 2 since specular objects joined the geometry, 3 since coloured F and
# split BSDFs' coatings, 4 since coatings shade with vertex normals and split patches'
# rays weigh their lobe's g(mu), 6 since buried rays drop out (solids: exposed_share) and
# rays that reach a split patch weigh its g(mu_o), 7 since entries record their inputs and
# a checksum, 8 since a mirror-world ray's random numbers no longer depend on the chunk it
# is traced in (nor a row's colour channels on its chunk's): F is the same for any blocks.
_FORMAT = 8

# Folders whose temporaries were swept, and folders found unwritable, by this process: one
# listdir and one warning per folder, however many entries a run stores.
_swept: set[str] = set()
_unwritable: set[str] = set()


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "diffrad", "form-factors")


def geometry_hash(patches: Patches) -> str:
    """The whole sha256 (hex) of everything form factors depend on in the patches: geometry,
    sidedness, specular objects, coatings and solids."""
    h = hashlib.sha256()
    for array in (patches.vertices, patches.faces, patches.tri_front, patches.tri_back,
                  patches.patch_tri, patches.patch_side):  # fmt: skip
        h.update(np.ascontiguousarray(array).tobytes())
        h.update(str(array.shape).encode())
    if patches.merged:  # which triangles make each patch (absent: one each)
        for array in (patches.patch_tris, patches.patch_start):
            h.update(np.ascontiguousarray(array).tobytes())
            h.update(str(array.shape).encode())
    for shape in patches.specular:  # specular objects occlude or redirect rays
        for array in (shape.vertices, shape.faces, shape.to_world, shape.normals, shape.uv):
            if array is not None:
                h.update(np.ascontiguousarray(array).tobytes())
        h.update(f"{shape.kind} {shape.flip_normals} {shape.bsdf}".encode())  # BSDF parameters
    for index, bsdf in patches.glossy:  # split BSDFs' coatings reflect rays on
        h.update(f"glossy {index} {bsdf} {COATING_BOUNCES}".encode())
    if patches.glossy and patches.vertex_normals is not None:  # the coatings' shading
        h.update(np.ascontiguousarray(patches.vertex_normals).tobytes())
    if patches.solid is not None:  # which triangles bury points (it depends on the lights)
        h.update(np.ascontiguousarray(patches.solid[patches.tri_shape]).tobytes())
    return h.hexdigest()


def cache_inputs(patches: Patches, method: str, options: dict) -> dict:
    """What an entry's key is made from, as the entry records it: ``options`` should be the
    method's effective options (its defaults filled in, ``effective_options``)."""
    # Through JSON once, so that it compares equal to what an entry reads back (tuples ...).
    return json.loads(json.dumps({
        "format": _FORMAT, "geometry": geometry_hash(patches), "method": method,
        "options": options, "n": int(patches.n),
    }, sort_keys=True))  # fmt: skip


def inputs_key(inputs: dict) -> str:
    """The 32-hex-digit key (file name) of ``cache_inputs``."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:32]


def entry_path(cache_dir: str, key: str) -> str:
    return os.path.join(cache_dir, f"{key}.npz")


def _checksum(arrays: dict) -> str:
    """sha256 over every array's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name} {a.dtype.str} {a.shape}\n".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _first_line(exc: BaseException) -> str:
    text = (str(exc).strip().splitlines() or [""])[0]
    text = "".join(c if c.isprintable() else "?" for c in text[:200])  # garbage stays one line
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _differences(found: dict, expect: dict) -> str:
    """Which inputs of an entry differ from this run's, in words (one line)."""
    if found.get("n") != expect.get("n"):
        return f"holds form factors of {found.get('n')} patches, not {expect.get('n')}"
    if found.get("format") != expect.get("format"):
        return f"has format {found.get('format')}, not {expect.get('format')}"
    if found.get("geometry") != expect.get("geometry"):
        return "was computed for another geometry (its geometry hash differs)"
    if found.get("method") != expect.get("method"):
        return f"was computed by method {found.get('method')!r}, not {expect.get('method')!r}"
    a, b = found.get("options") or {}, expect.get("options") or {}
    diff = [f"{k}={a.get(k)!r}, not {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k)]  # fmt: skip
    if diff:
        return f"was computed with other options ({'; '.join(diff)})"
    return "records other inputs than this run's"


def _shape_error(d: dict, n: int) -> str | None:
    """Why the arrays of an entry do not make form factors of n patches, or None."""
    shape = {k: np.shape(v) for k, v in d.items()}
    if "recv" in d:  # hierarchical links
        sizes = d["sizes"]
        total = int(sizes.sum()) if sizes.ndim == 1 and len(sizes) else -1
        m = shape["values"]
        if sizes.ndim != 1 or not len(sizes) or int(sizes[0]) != n:
            return f"sizes {sizes.tolist()} do not start with {n} patches"
        if shape["parent"] != (n,) or shape["node_area"] != (total,):
            return f"parent {shape['parent']} or node_area {shape['node_area']} do not fit"
        if len(m) != 1 or shape["recv"] != m or shape["send"] != m:
            return f"recv {shape['recv']}, send {shape['send']}, values {m} differ"
        ids = np.concatenate([d["recv"], d["send"]])
        if len(ids) and (ids.min() < 0 or ids.max() >= total):
            return "links name nodes outside the hierarchy"
        return None
    indptr, indices = d["indptr"], d["indices"]
    if shape["indptr"] != (n + 1,) or indptr[0] != 0 or np.any(np.diff(indptr) < 0):
        return f"indptr of shape {shape['indptr']} is no CSR row pointer for {n} rows"
    nnz = int(indptr[-1])
    if shape["indices"] != (nnz,) or shape["values"] not in ((nnz,), (nnz, 3)):
        return f"indices {shape['indices']} and values {shape['values']} do not hold {nnz}"
    if nnz and (indices.min() < 0 or indices.max() >= n):
        return f"column indices outside [0, {n})"
    if "exposed_share" in d and shape["exposed_share"] != (n,):
        return f"exposed_share of shape {shape['exposed_share']}, not ({n},)"
    return None


def _read(path: str, n: int, expect: dict) -> FormFactors | LinkedFormFactors | str | None:
    """The entry at path, None if there is none, or why it cannot be trusted."""
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as data:
            d = {name: data[name] for name in data.files}  # reads (and CRC-checks) it all
    except (FileNotFoundError, NotADirectoryError):
        return None  # a miss (NotADirectory: the cache folder is a file; store says so)
    except Exception as exc:  # noqa: BLE001 - truncated, garbage, bad CRC, zlib, permission
        return f"is unreadable ({_first_line(exc)})"
    if "inputs" not in d or "checksum" not in d:
        return "records no inputs or checksum (an older format or another file)"
    stored = str(d.pop("checksum"))
    if _checksum(d) != stored:
        return "fails its checksum (damaged)"
    try:
        found = json.loads(str(d["inputs"]))
    except ValueError as exc:
        return f"has unreadable inputs ({_first_line(exc)})"
    if found != expect:
        return _differences(found if isinstance(found, dict) else {}, expect)
    try:
        if int(d["n"]) != n:
            return f"holds form factors of {int(d['n'])} patches, not {n}"
        why = _shape_error(d, n)
        if why:
            return f"has inconsistent arrays ({why})"
        if "recv" in d:
            return LinkedFormFactors(
                n=n,
                parent=d["parent"],
                sizes=tuple(int(s) for s in d["sizes"]),
                node_area=d["node_area"],
                recv=d["recv"],
                send=d["send"],
                values=d["values"],
                method=str(d["method"]),
                options=json.loads(str(d["options"])),
                info=json.loads(str(d["info"])),
            )
        return FormFactors(
            n=n,
            indptr=d["indptr"],
            indices=d["indices"],
            values=d["values"],
            method=str(d["method"]),
            options=json.loads(str(d["options"])),
            exposed_share=d.get("exposed_share"),
        )
    except (KeyError, ValueError, TypeError, IndexError) as exc:  # arrays missing or odd
        return f"has inconsistent arrays ({_first_line(exc)})"


def load_cached(
    cache_dir: str, key: str, *, expect: dict
) -> FormFactors | LinkedFormFactors | None:
    """The entry ``key`` in ``cache_dir`` if it holds form factors of exactly ``expect`` (the
    ``cache_inputs`` of this run, patch count included); else None, with one warning naming
    the file and why when an entry was there but is not to be trusted."""
    sweep_temporaries(cache_dir)
    path = entry_path(cache_dir, key)
    result = _read(path, int(expect["n"]), expect)
    if isinstance(result, str):
        warnings.warn(f"form-factor cache entry {path} {result}: recomputing it", stacklevel=2)
        return None
    return result


def sweep_temporaries(cache_dir: str) -> None:
    """Remove the temporaries of this host's processes that died while writing to
    ``cache_dir`` (``_core._atomic``): once per folder and process, one listdir."""
    if cache_dir in _swept or os.name != "posix":  # os.kill(pid, 0) kills on Windows
        return
    _swept.add(cache_dir)
    remove_dead_temporaries(cache_dir)


def store_cached(
    cache_dir: str, key: str, ff: FormFactors | LinkedFormFactors, *, inputs: dict
) -> bool:
    """Write ``ff`` as entry ``key``, recording ``inputs`` (its ``cache_inputs``) and a
    checksum; an existing entry is replaced atomically. False, with one warning per folder,
    when the folder cannot be written (the run goes on without caching)."""
    if cache_dir in _unwritable:
        return False
    if isinstance(ff, LinkedFormFactors):
        arrays = {
            "parent": ff.parent,
            "sizes": np.array(ff.sizes),
            "node_area": ff.node_area,
            "recv": ff.recv,
            "send": ff.send,
            "info": np.array(json.dumps(ff.info)),
        }
    else:
        arrays = {"indptr": ff.indptr, "indices": ff.indices}
        if ff.exposed_share is not None:
            arrays["exposed_share"] = ff.exposed_share
    arrays.update(
        n=np.array(ff.n),
        values=ff.values,
        method=np.array(ff.method),
        options=np.array(json.dumps(ff.options)),
        inputs=np.array(json.dumps(inputs, sort_keys=True)),
    )
    arrays["checksum"] = np.array(_checksum(arrays))
    # A temporary of its own (host, PID: a dead writer's is swept; token: two writers in one
    # process), renamed into place: readers see a whole entry, the old or the new, never a mix.
    try:
        os.makedirs(cache_dir, exist_ok=True)
        sweep_temporaries(cache_dir)
        with atomic_file(entry_path(cache_dir, key)) as tmp, open(tmp, "wb") as f:
            np.savez(f, **arrays)
    except (OSError, WriteError) as exc:  # read-only, permission, full disk, a file in the way
        _unwritable.add(cache_dir)
        why = exc.reason if isinstance(exc, WriteError) else _first_line(exc)
        warnings.warn(
            f"form-factor cache {cache_dir} cannot be written ({why}): continuing without caching",
            stacklevel=2,
        )
        return False
    return True
