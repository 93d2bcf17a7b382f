"""No crash in repeated renders of a saved solution (issue 31, item 6).

``diffrad render DIR`` of the staircase segfaulted in ``mi.render`` in 8 of 10 tries: the
solution's textured area emitter (``Patches.textures``) outlived the Mitsuba scene
``load_solution`` loaded it from, so its shape pointer dangled, and Mitsuba's path tracer
(the derived scene's eye pass) traces every live emitter in its calls over emitters
(docs/upstream/render-segfault.md). A plate under a textured area light reproduces it
(SIGSEGV in 4 of 4 renders before the fix); the grid of boxes makes the scene larger.
Every render runs in a process of its own, so that a crash fails the test, not pytest.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffrad._core._imageio import read_exr, write_exr

ROOT = Path(__file__).resolve().parent.parent
STAIRCASE = ROOT.parent / "shared" / "real-scenes" / "staircase" / "scene.xml"
RENDERS = 5
# Two renders of one solution with one seed differ by an ulp in some pixels, with or without
# the fix (Dr.Jit's film accumulation order varies between runs): equal up to float rounding.
RTOL, ATOL = 1e-5, 1e-7

# After load_solution, free everything it dropped and reuse the memory (as any allocation may)
# before rendering 5 times in this one process: a dangling shape pointer then always crashes.
ONE_PROCESS = """
import gc, json, sys
import numpy as np
import diffrad
from diffrad._core._imageio import write_exr
from diffrad._render._view import render
from diffrad._scene._load import load_mitsuba
from diffrad._solvers._saved import load_solution
diffrad.set_variant("llvm_ad_rgb")
folder, out = sys.argv[1], sys.argv[2]
patches, radiosity, scene_path = load_solution(folder)
rendered = json.load(open(f"{folder}/report.json"))["render"]  # as the solve rendered it
keys = ("spp", "smooth", "final_gather", "max_bounces", "eye_pass", "direct")
view = {k: rendered[k] for k in keys if k in rendered}
gc.collect()
junk = [bytearray(b"\\x41" * n) for n in range(256, 4096, 8) for _ in range(4)]
scene = load_mitsuba(scene_path)
for k in range(int(sys.argv[3])):
    img = render(patches, radiosity, scene, **view, show_progress=False)
    write_exr(f"{out}/one_{k}.exr", img)
"""


def _scene(tmp_path: Path, boxes: int = 6) -> str:
    """A rough-plastic plate [-2, 2]^2 (a split BSDF: the derived scene's eye pass, as on the
    staircase) under a 3 x 3 checkerboard area light, with a ``boxes`` x ``boxes`` grid of
    diffuse cubes on it."""
    i, j = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    texels = np.where(((i + j) % 2 == 0)[..., None], np.float32(4.0), np.float32(12.0))
    write_exr(str(tmp_path / "light.exr"), (texels * np.ones(3, np.float32)).astype(np.float32))
    cubes = "".join(
        f'<shape type="cube"><transform name="to_world"><scale value="0.12"/>'
        f'<translate x="{-1.5 + 3.0 * a / (boxes - 1):.4f}" y="{-1.5 + 3.0 * b / (boxes - 1):.4f}"'
        f' z="0.12"/></transform><bsdf type="diffuse"><rgb name="reflectance" '
        f'value="{0.2 + 0.6 * a / boxes:.3f}, 0.5, {0.2 + 0.6 * b / boxes:.3f}"/></bsdf></shape>'
        for a in range(boxes)
        for b in range(boxes)
    )
    body = (
        '<shape type="rectangle" id="plate"><transform name="to_world"><scale value="2"/>'
        '</transform><bsdf type="roughplastic"><float name="alpha" value="0.2"/></bsdf></shape>'
        '<shape type="rectangle" id="light"><transform name="to_world"><scale value="0.5"/>'
        '<rotate x="1" angle="180"/><translate z="2"/></transform><emitter type="area">'
        '<texture type="bitmap" name="radiance"><string name="filename" value="light.exr"/>'
        '<boolean name="raw" value="true"/></texture></emitter></shape>'
        f"{cubes}"
        '<sensor type="perspective"><float name="fov" value="60"/><transform name="to_world">'
        '<lookat origin="0, -3, 3" target="0, 0, 0" up="0, 0, 1"/></transform>'
        '<film type="hdrfilm"><integer name="width" value="64"/><integer name="height" '
        'value="48"/></film><sampler type="independent"><integer name="sample_count" '
        'value="16"/></sampler></sensor>'
    )
    path = tmp_path / "scene.xml"
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


def _diffrad(*args: str, timeout: float) -> subprocess.CompletedProcess:
    exe = str(Path(sys.executable).with_name("diffrad"))
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=timeout,
                          cwd=os.path.dirname(exe), check=False)  # fmt: skip


def _check(run: subprocess.CompletedProcess, what: str) -> None:
    # -11: SIGSEGV (exit 139 in a shell)
    assert run.returncode == 0, f"{what}: exit {run.returncode}\n{run.stderr[-3000:]}"


def _renders_agree(folder: Path, images: list[Path]) -> None:
    """Each image is the solve's own (rendered while its scene was alive) up to rounding."""
    reference = read_exr(str(folder / "radiosity.exr"))
    assert float(reference.mean()) > 0
    for path in images:
        np.testing.assert_allclose(read_exr(str(path)), reference, rtol=RTOL, atol=ATOL,
                                   err_msg=str(path))  # fmt: skip


@pytest.mark.slow
def test_saved_solution_renders_five_times(tmp_path):
    """``diffrad render DIR`` 5 times in a row, each in its own process as a user runs it:
    no crash, and every image equal to the one the solve rendered."""
    folder = tmp_path / "solved"
    _check(_diffrad("solve", _scene(tmp_path), "--out", str(folder), "--quiet",
                    "--no-error-estimate", timeout=900), "solve")  # fmt: skip
    images = []
    for k in range(RENDERS):
        out = tmp_path / f"render_{k}.exr"
        run = _diffrad("render", str(folder), "--out", str(out), "--quiet",
                       "--no-error-estimate", timeout=900)  # fmt: skip
        _check(run, f"render {k + 1} of {RENDERS}")
        images.append(out)
    _renders_agree(folder, images)


@pytest.mark.slow
def test_saved_solution_renders_five_times_in_one_process(tmp_path):
    """5 renders in one process after ``load_solution``, with the memory it released reused
    first (which makes a dangling pointer crash every time, not in most runs)."""
    folder = tmp_path / "solved"
    _check(_diffrad("solve", _scene(tmp_path), "--out", str(folder), "--quiet",
                    "--no-error-estimate", timeout=900), "solve")  # fmt: skip
    run = subprocess.run(
        [sys.executable, "-c", ONE_PROCESS, str(folder), str(tmp_path), str(RENDERS)],
        capture_output=True, text=True, timeout=1800, check=False, cwd=tmp_path,
    )  # fmt: skip
    _check(run, "5 renders in one process")
    _renders_agree(folder, [tmp_path / f"one_{k}.exr" for k in range(RENDERS)])


@pytest.mark.slow
@pytest.mark.skipif(not STAIRCASE.is_file(), reason=f"{STAIRCASE} absent (../shared)")
@pytest.mark.skipif(
    os.environ.get("DIFFRAD_STRESS_STAIRCASE") != "1",
    reason="set DIFFRAD_STRESS_STAIRCASE=1: the staircase's solve takes ~2 min and the first "
    "render's kernel ~7 min to compile per pass on 2 cores",
)
def test_staircase_renders_five_times(tmp_path):
    """The reported case: the staircase solved at the defaults, rendered 5 times (at 4 spp,
    one pass: the crash came while tracing, before any sample was taken)."""
    folder = tmp_path / "staircase"
    _check(_diffrad("solve", str(STAIRCASE), "--out", str(folder), "--quiet", "--no-render",
                    "--no-error-estimate", timeout=3600), "solve")  # fmt: skip
    images = []
    for k in range(RENDERS):
        out = tmp_path / f"render_{k}.exr"
        run = _diffrad("render", str(folder), "--out", str(out), "--quiet", "--spp", "4",
                       "--no-error-estimate", timeout=3600)  # fmt: skip
        _check(run, f"render {k + 1} of {RENDERS}")
        images.append(out)
    first = read_exr(str(images[0]))
    for path in images[1:]:
        np.testing.assert_allclose(read_exr(str(path)), first, rtol=RTOL, atol=ATOL)
