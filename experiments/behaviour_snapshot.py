"""Behaviour snapshot of the ``diffrad`` command line, for checking refactors.

    python experiments/behaviour_snapshot.py [--python-path DIR] --out DIR
    python experiments/behaviour_snapshot.py --diff A.json B.json

The first form runs a fixed set of CLI invocations, each as a whole process with cwd = the
repository root and a fresh temporary directory (outputs, ``--cache`` and XDG_CACHE_HOME), and
writes DIR/snapshot.json: per invocation the exit code, stdout and stderr with volatile parts
stripped (timings such as "1.23 s", the temporary directory, tqdm progress bars), every JSON
output (report.json, fit.json, ``--json`` stdout) with its timing fields blanked, and for every
file written a sha256 and, for images and arrays, a content digest and statistics (EXRs are
read with the OpenEXR package directly, so the snapshot does not depend on diffrad's layout).

``--python-path DIR`` is prepended to the children's PYTHONPATH, e.g. a worktree of the code
before a refactor. The children run with PYTHONSAFEPATH=1: with ``python -c`` and cwd = the
repository root, Python would otherwise put the cwd before PYTHONPATH and import the working
tree's diffrad whatever --python-path says. The diffrad each child imported is recorded.

With Dr.Jit's default thread pool the baseline is not bitwise reproducible run to run: the
float32 scatter-adds of the Jacobi / Gauss-Seidel products and of Mitsuba's film accumulation
run in thread order (B ~1e-9 relative, solver residual/history up to ~1e-4 relative, pixels
~1e-7). ``--drjit-threads 1`` (drjit.set_thread_count(1) in each child) made two baseline runs
equal bit for bit: use it to compare a refactor with the baseline exactly.

The second form prints every entry that differs between two snapshots (numbers with the size of
the difference) and exits 1 if any does, 0 if they are equal. Wall times are recorded under
"meta" and never compared.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CLI = "import sys, diffrad; from diffrad._cli import main; sys.exit(main())"
# --drjit-threads N: Dr.Jit's thread pool set before the CLI runs (it reads no environment)
THREADS = "import drjit; drjit.set_thread_count({n}); "
WHERE = "import diffrad, os; print(os.path.dirname(os.path.abspath(diffrad.__file__)))"
SNAPSHOT_FORMAT = 1

# JSON keys whose values are wall-clock times: kept as keys (the stage names are behaviour),
# their values replaced by this marker.
TIMING_KEYS = {"timings_s", "seconds", "wall_s", "time_s"}
TIMING = "<timing>"

CORNELL = "scenes/cornell_box.xml"
SPECULAR = "scenes/cornell_specular.xml"
MALFORMED_XML = '<?xml version="1.0"?>\n<scene version="3.0.0">\n  <shape type="rectangle">\n'


def _cases() -> list[dict]:
    """The invocations, in order (later ones read earlier ones' outputs). ``{T}`` is the
    run's temporary directory; ``cache`` names a per-case cache folder (None: a fresh one)."""

    def solve(name, *extra, scene=CORNELL, cache=None):
        cache_dir = "{T}/cache/" + (cache or name)
        return {"name": name, "args": ["solve", scene, "--out", f"{{T}}/{name}",
                                       "--cache", cache_dir, *extra]}  # fmt: skip

    lookat = ["--lookat", "0,0.2,3.5", "0,-0.1,0", "0,1,0", "--fov", "50"]
    cases = [
        # help texts (argparse layout is fixed by COLUMNS below)
        {"name": "help_main", "args": ["--help"]},
        *({"name": f"help_{c.replace('-', '_')}", "args": [c, "--help"]}
          for c in ("solve", "render", "form-factors", "reference", "compare", "fit")),
        # solves
        solve("solve_default", "--json"),
        solve("solve_gauss_seidel", "--solver", "gauss-seidel", "--json"),
        solve("solve_southwell", "--solver", "southwell", "--json"),
        solve("solve_progressive", "--solver", "progressive", "--json"),
        solve("solve_hemicube", "--form-factors", "hemicube", "--resolution", "16", "--json"),
        solve("solve_final_gather", "--final-gather", "4", "--spp", "4", "--json"),
        solve("solve_direct_coarse", "--solver", "direct", "--max-edge", "0.5", "--rays", "256",
              "--json"),
        solve("solve_frames_draft", "--quality", "draft", "--spp", "4", "--frames", "8",
              "--json"),
        solve("solve_specular_draft", "--quality", "draft", "--spp", "4", "--json",
              scene=SPECULAR),
        # warnings on stderr: --max-iter reached; specular objects only occlude for hemicube
        solve("solve_max_iter_warning", "--quality", "draft", "--max-iter", "3", "--no-render",
              "--json"),
        solve("solve_specular_hemicube_warning", "--form-factors", "hemicube", "--resolution",
              "8", "--quality", "draft", "--no-render", "--json", scene=SPECULAR),
        # the form-factor cache of solve_default, on purpose: a cache hit, text output
        solve("solve_default_cache_hit", cache="solve_default"),
        # form factors
        {"name": "form_factors_json", "args": ["form-factors", CORNELL, "--rays", "64", "--json"]},
        {"name": "form_factors_table", "args": ["form-factors", CORNELL, "--rays", "64"]},
        # new views of a saved solution
        {"name": "render_default", "args": ["render", "{T}/solve_default",
                                            "--out", "{T}/render_default/view.exr"]},
        {"name": "render_lookat", "args": ["render", "{T}/solve_default",
                                           "--out", "{T}/render_lookat/view.exr", *lookat,
                                           "--spp", "4"]},
        {"name": "render_specular_final_gather",
         "args": ["render", "{T}/solve_specular_draft",
                  "--out", "{T}/render_specular_final_gather/v.exr",
                  "--final-gather", "2", "--spp", "2"]},
        {"name": "reference", "args": ["reference", CORNELL, "--spp", "16",
                                       "--out", "{T}/reference/ref.exr"]},
        # comparisons
        {"name": "compare_json", "args": ["compare", "{T}/solve_final_gather/radiosity.exr",
                                          "{T}/solve_default/radiosity.exr", "--json"]},
        {"name": "compare_text_error_image", "mkdir": ["compare_text_error_image"],
         "args": ["compare", "{T}/solve_default/radiosity.exr", "{T}/reference/ref.exr",
                  "--error-image", "{T}/compare_text_error_image/error.png"]},
        # the error image's folder does not exist (the baseline: internal error, exit 1)
        {"name": "compare_error_image_no_folder",
         "args": ["compare", "{T}/solve_default/radiosity.exr", "{T}/reference/ref.exr",
                  "--error-image", "{T}/compare_error_image_no_folder/error.png"]},
        # inverse: the light's emission from the path-traced reference
        {"name": "fit_emission",
         "args": ["fit", CORNELL, "--target", "{T}/reference/ref.exr",
                  "--fit", "emission:light", "--rays", "128", "--spp", "4",
                  "--out", "{T}/fit_emission", "--json"]},
        # bad input: exit code and the one line on stderr
        solve("bad_missing_scene", scene="scenes/no_such_scene.xml"),
        solve("bad_rays_0", "--rays", "0"),
        solve("bad_max_edge_negative", "--max-edge", "-1"),
        solve("bad_malformed_xml", scene="{T}/malformed.xml"),
        {"name": "bad_exists_no_overwrite",  # solve_default's outputs are there
         "args": ["solve", CORNELL, "--out", "{T}/solve_default",
                  "--cache", "{T}/cache/bad_exists_no_overwrite"]},
        solve("bad_unknown_solver", "--solver", "cg"),
        solve("bad_unknown_ff_method", "--form-factors", "radiance"),
        {"name": "bad_form_factors_rays_0", "args": ["form-factors", CORNELL, "--rays", "0"]},
        {"name": "bad_render_no_solution",
         "args": ["render", "{T}/no_such_dir", "--out", "{T}/bad_render_no_solution/v.exr"]},
        {"name": "bad_compare_missing",
         "args": ["compare", "{T}/no_such.exr", "{T}/solve_default/radiosity.exr"]},
        {"name": "bad_fit_unknown_shape",
         "args": ["fit", CORNELL, "--target", "{T}/solve_default/radiosity.exr",
                  "--fit", "emission:nope", "--out", "{T}/bad_fit_unknown_shape"]},
    ]  # fmt: skip
    return cases


# ---------------------------------------------------------------------------------------------
# normalisation


_TQDM = re.compile(r"\d+%\||\|\s*\d+/\d+\s*\[|\d+(\.\d+)?(it|chunk|s)/s\]|\?\w+/s\]")
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
_SECONDS = re.compile(r"(?<![\w.])\d+(?:\.\d+)?(?:[eE][-+]?\d+)? ?(?:s|ms|us|µs)\b")


class Normaliser:
    def __init__(self, tmp: str):
        # longest first: the resolved form of the temp dir may contain the plain one
        subs = {os.path.realpath(tmp): "<TMP>", tmp: "<TMP>", str(REPO): "<REPO>"}
        self.subs = sorted(subs.items(), key=lambda kv: -len(kv[0]))

    def paths(self, text: str) -> str:
        for old, new in self.subs:
            text = text.replace(old, new)
        return text

    def text(self, text: str, *, blank_lines: bool = True) -> str:
        """Paths and timings replaced, tqdm progress output (\\r-separated) dropped; on stderr
        (``blank_lines=False``) also the empty lines that tqdm's clearing leaves."""
        text = _ANSI.sub("", self.paths(text))
        lines = []
        for line in text.split("\n"):
            kept = [p for p in line.split("\r") if p.strip() and not _TQDM.search(p)]
            if kept or (blank_lines and not line.strip()):
                lines.append(_SECONDS.sub("<T> s", "".join(kept)))
        while lines and not lines[-1]:
            lines.pop()
        return "\n".join(lines)

    def json(self, value, key: str | None = None):
        if key in TIMING_KEYS:
            return _blank_timings(value)
        if isinstance(value, dict):
            return {k: self.json(v, k) for k, v in value.items()}
        if isinstance(value, list):
            return [self.json(v) for v in value]
        if isinstance(value, str):
            return self.paths(value)
        if isinstance(value, float) and not math.isfinite(value):
            return repr(value)  # keep snapshot.json strict JSON
        return value


def _blank_timings(value):
    if isinstance(value, dict):
        return {k: _blank_timings(v) for k, v in value.items()}
    return TIMING


# ---------------------------------------------------------------------------------------------
# files


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _array_record(a) -> dict:
    import numpy as np

    a = np.asarray(a)
    rec = {"dtype": str(a.dtype), "shape": list(a.shape),
           "sha256": hashlib.sha256(a.tobytes(order="C")).hexdigest()}  # fmt: skip
    if a.dtype.kind in "fiub" and a.size:
        x = a.astype(np.float64)
        finite = np.isfinite(x)
        rec["nonfinite"] = int(a.size - np.count_nonzero(finite))
        if finite.any():
            rec.update(mean=float(x[finite].mean()), min=float(x[finite].min()),
                       max=float(x[finite].max()))  # fmt: skip
    if a.ndim == 0:
        rec["value"] = a.item()
    return rec


def _exr_record(path: Path) -> dict:
    import numpy as np
    import OpenEXR

    with OpenEXR.File(str(path)) as f:  # read everything before the file closes
        header = {k: " ".join(str(v).split()) for k, v in sorted(f.header().items())}
        channels = {k: np.array(v.pixels) for k, v in sorted(f.channels().items())}
    return {"header": header, "channels": {k: _array_record(v) for k, v in channels.items()}}


def _file_record(path: Path, norm: Normaliser) -> dict:
    rec: dict = {"bytes": path.stat().st_size, "sha256": _sha256_file(path)}
    suffix = path.suffix.lower()
    try:
        if suffix == ".exr":
            rec["exr"] = _exr_record(path)
        elif suffix == ".npz":
            import numpy as np

            # zip members carry write times: the file hash varies, the arrays must not
            with np.load(path, allow_pickle=False) as data:
                rec["arrays"] = {k: _array_record(data[k]) for k in sorted(data.files)}
                rec["arrays"] = norm.json(rec["arrays"])
            rec["sha256"] = rec["bytes"] = "<zip: see arrays>"
        elif suffix == ".png":
            import numpy as np
            from PIL import Image

            with Image.open(path) as im:
                rec["png"] = {"mode": im.mode, **_array_record(np.asarray(im))}
        elif suffix == ".json":
            rec["json"] = norm.json(json.loads(path.read_text()))
            rec["sha256"] = rec["bytes"] = "<see json>"  # it holds timings
        elif suffix in (".csv", ".xml", ".txt"):
            rec["text"] = norm.text(path.read_text())
    except Exception as exc:  # record the failure, do not hide the file
        rec["read_error"] = f"{type(exc).__name__}: {exc}"
    return rec


def _tree(root: Path, norm: Normaliser) -> dict:
    if not root.exists():
        return {}
    return {
        str(p.relative_to(root)): _file_record(p, norm)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# ---------------------------------------------------------------------------------------------
# running


def _env(python_path: str | None, tmp: Path, name: str) -> dict:
    env = dict(os.environ)
    if python_path:
        old = env.get("PYTHONPATH")
        env["PYTHONPATH"] = os.pathsep.join([os.path.abspath(python_path)] + ([old] if old else []))
    env["PYTHONSAFEPATH"] = "1"  # no cwd on sys.path: PYTHONPATH decides which diffrad
    env["XDG_CACHE_HOME"] = str(tmp / "xdg" / name)
    env["MPLCONFIGDIR"] = str(tmp / "matplotlib")  # its font cache is no diffrad output
    env["COLUMNS"] = "100"  # argparse help layout
    env.pop("DIFFRAD_DEBUG", None)
    env.pop("DIFFRAD_REFERENCE_SPP", None)
    return env


def _run_case(case: dict, python: str, python_path: str | None, tmp: Path, norm: Normaliser,
              timeout: float, threads: int | None) -> dict:  # fmt: skip
    name = case["name"]
    args = [a.replace("{T}", str(tmp)) for a in case["args"]]
    env = _env(python_path, tmp, name)
    for folder in case.get("mkdir", ()):
        (tmp / folder).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        code = CLI if threads is None else THREADS.format(n=threads) + CLI
        proc = subprocess.run([python, "-c", code, *args], cwd=REPO, env=env, capture_output=True,
                              text=True, timeout=timeout, stdin=subprocess.DEVNULL)  # fmt: skip
        rc, out, err = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as exc:
        rc = "timeout"
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        err = exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")
    wall = time.perf_counter() - t0
    entry: dict = {"args": [norm.paths(a) for a in args], "exit_code": rc}
    try:
        entry["stdout_json"] = norm.json(json.loads(out))
    except ValueError:
        entry["stdout"] = norm.text(out)
    entry["stderr"] = norm.text(err, blank_lines=False)
    entry["files"] = _tree(tmp / name, norm)
    entry["cache_files"] = _tree(tmp / "cache" / name, norm)
    entry["xdg_cache_files"] = _tree(tmp / "xdg" / name, norm)
    return {"entry": entry, "wall_s": wall}


def _which_diffrad(python: str, python_path: str | None, tmp: Path) -> str:
    proc = subprocess.run([python, "-c", WHERE], cwd=REPO, env=_env(python_path, tmp, "where"),
                          capture_output=True, text=True)  # fmt: skip
    return proc.stdout.strip() or proc.stderr.strip()


def snapshot(out_dir: Path, python: str, python_path: str | None, only: list[str] | None,
             timeout: float, keep: bool, threads: int | None) -> Path:  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix="diffrad_snapshot_"))
    norm = Normaliser(str(tmp))
    (tmp / "malformed.xml").write_text(MALFORMED_XML)
    where = _which_diffrad(python, python_path, tmp)
    print(f"diffrad from {where}; temporary directory {tmp}", file=sys.stderr)
    entries, walls = {}, {}
    t0 = time.perf_counter()
    try:
        for case in _cases():
            if only and case["name"] not in only:
                continue
            result = _run_case(case, python, python_path, tmp, norm, timeout, threads)
            entries[case["name"]] = result["entry"]
            walls[case["name"]] = round(result["wall_s"], 3)
            print(f"  {case['name']:32s} exit {result['entry']['exit_code']!s:>3s} "
                  f"{result['wall_s']:6.1f} s", file=sys.stderr)  # fmt: skip
    finally:
        if keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    total = time.perf_counter() - t0
    meta = {
        "format": SNAPSHOT_FORMAT,
        "python": python,
        "python_path": python_path,
        "diffrad_package": where,
        "drjit_threads": threads,
        "wall_s": walls,
        "total_wall_s": round(total, 3),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "snapshot.json"
    with open(path, "w") as f:
        json.dump({"meta": meta, "entries": entries}, f, indent=1, sort_keys=False)
        f.write("\n")
    print(f"{len(entries)} invocations in {total:.1f} s: {path}", file=sys.stderr)
    return path


# ---------------------------------------------------------------------------------------------
# diff


def _num(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _num_diff(a: float, b: float) -> str:
    d = abs(a - b)
    scale = max(abs(a), abs(b))
    rel = f", rel {d / scale:.3g}" if scale else ""
    return f"{a!r} vs {b!r} (abs {d:.3g}{rel})"


def _compare(a, b, path: str, out: list[str]) -> None:
    if _num(a) and _num(b):
        if a != b:
            out.append(f"{path}: {_num_diff(a, b)}")
        return
    if type(a) is not type(b):
        out.append(f"{path}: {type(a).__name__} {_short(a)} vs {type(b).__name__} {_short(b)}")
        return
    if isinstance(a, dict):
        for k in a.keys() - b.keys():
            out.append(f"{path}/{k}: only in A")
        for k in b.keys() - a.keys():
            out.append(f"{path}/{k}: only in B")
        for k in a:
            if k in b:
                _compare(a[k], b[k], f"{path}/{k}", out)
        if list(a) != list(b) and a.keys() == b.keys():
            out.append(f"{path}: same keys, different order")
        return
    if isinstance(a, list):
        if len(a) != len(b):
            out.append(f"{path}: length {len(a)} vs {len(b)}")
        if all(_num(x) for x in a + b):  # numeric vectors: one summary line
            pairs = [(x, y) for x, y in zip(a, b, strict=False) if x != y]
            if pairs:
                worst = max(pairs, key=lambda p: abs(p[0] - p[1]))
                out.append(f"{path}: {len(pairs)} of {min(len(a), len(b))} numbers differ, "
                           f"largest {_num_diff(*worst)}")  # fmt: skip
            return
        for k, (x, y) in enumerate(zip(a, b, strict=False)):
            _compare(x, y, f"{path}[{k}]", out)
        return
    if isinstance(a, str) and a != b:
        if "\n" in a or "\n" in b:
            import difflib

            lines = list(difflib.unified_diff(a.splitlines(), b.splitlines(), "A", "B",
                                              lineterm="", n=1))  # fmt: skip
            out.append(f"{path}: text differs\n    " + "\n    ".join(lines[2:40]))
        else:
            out.append(f"{path}: {a!r} vs {b!r}")
        return
    if a != b:
        out.append(f"{path}: {_short(a)} vs {_short(b)}")


def _short(x) -> str:
    s = json.dumps(x)
    return s if len(s) <= 80 else s[:77] + "..."


def diff(path_a: Path, path_b: Path, max_lines: int) -> int:
    a = json.loads(Path(path_a).read_text())
    b = json.loads(Path(path_b).read_text())
    ma, mb = a["meta"], b["meta"]
    print(f"A: {path_a} (diffrad from {ma.get('diffrad_package')}, {ma.get('total_wall_s')} s)")
    print(f"B: {path_b} (diffrad from {mb.get('diffrad_package')}, {mb.get('total_wall_s')} s)")
    if ma.get("drjit_threads") != mb.get("drjit_threads"):
        print(f"note: --drjit-threads {ma.get('drjit_threads')} vs {mb.get('drjit_threads')}")
    ea, eb = a["entries"], b["entries"]
    differing = 0
    for name in list(ea) + [n for n in eb if n not in ea]:
        if name not in eb or name not in ea:
            print(f"[{name}] only in {'A' if name in ea else 'B'}")
            differing += 1
            continue
        lines: list[str] = []
        _compare(ea[name], eb[name], "", lines)
        if lines:
            differing += 1
            print(f"[{name}] {len(lines)} difference(s)")
            for line in lines[:max_lines]:
                print("  " + line)
            if len(lines) > max_lines:
                print(f"  ... {len(lines) - max_lines} more")
    same = len(set(ea) & set(eb)) - sum(1 for n in ea if n in eb and ea[n] != eb[n])
    print(f"{same} entries equal, {differing} differ")
    return 1 if differing else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", metavar="DIR", help="write DIR/snapshot.json")
    p.add_argument("--python-path", metavar="DIR", help="prepended to the children's PYTHONPATH")
    p.add_argument("--python", default=sys.executable, help="interpreter of the children")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these invocations")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per invocation")
    p.add_argument("--drjit-threads", type=int, metavar="N",
                   help="drjit.set_thread_count(N) in each child (default: Dr.Jit's own; 1 makes "
                   "parallel float sums run in one order)")  # fmt: skip
    p.add_argument("--keep", action="store_true", help="keep the temporary directory")
    p.add_argument("--diff", nargs=2, metavar=("A.json", "B.json"), help="compare snapshots")
    p.add_argument("--max-lines", type=int, default=30, help="--diff: lines per entry")
    p.add_argument("--list", action="store_true", help="print the invocations and exit")
    args = p.parse_args(argv)
    if args.list:
        for case in _cases():
            print(f"{case['name']:32s} diffrad {' '.join(case['args'])}")
        return 0
    if args.diff:
        return diff(Path(args.diff[0]), Path(args.diff[1]), args.max_lines)
    if not args.out:
        p.error("--out DIR or --diff A.json B.json is required")
    snapshot(
        Path(args.out),
        args.python,
        args.python_path,
        args.only,
        args.timeout,
        args.keep,
        args.drjit_threads,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
