#!/usr/bin/env bash
# The main job: set up, solve and render the default scene (the Cornell box) at the default
# quality (its image is a final gather over the solution), path-trace a reference of the same
# file, and report the error, then re-render the same solution as the plain patch view (no
# final gather) and report its error too. Outputs go to out/cornell_box/.
# DIFFRAD_REFERENCE_SPP sets the reference's samples per pixel (default 2048); the reference
# is cached and reused while the scene file is unchanged.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
scene=${1:-scenes/cornell_box.xml}
name=$(basename "$scene" .xml)
out=out/$name
spp=${DIFFRAD_REFERENCE_SPP:-2048}
mkdir -p "$out"
dr=.venv/bin/diffrad

$dr solve "$scene" --out "$out" --overwrite
ref="$out/reference_${spp}spp.exr"
if [ ! -f "$ref" ] || [ "$scene" -nt "$ref" ]; then
  $dr reference "$scene" --spp "$spp" --out "$ref" --overwrite
fi
echo
echo "radiosity image: $out/radiosity.png ($out/radiosity.exr)"
echo "reference image: ${ref%.exr}.png ($ref)"
echo "report:          $out/report.json"
echo "error image:     $out/error.png"
echo "estimated error: $out/error_estimate.png (diffrad's own estimate, without a reference)"
echo -n "estimated relative MSE (report.json estimated_error): "
.venv/bin/python -c "import json, sys; print(json.load(open(sys.argv[1]))['estimated_error']['image_rel_mse'])" "$out/report.json"
echo -n "error against the ${spp}-spp path-traced reference: "
$dr compare "$out/radiosity.exr" "$ref" --error-image "$out/error.png" --overwrite
# The same solution without the final gather (the patches as solved, at the film's spp): a
# new render, no new solve.
$dr render "$out" --out "$out/patches_view.exr" --final-gather 0 --overwrite --quiet
echo "patch view:      $out/patches_view.png ($out/patches_view.exr)"
echo -n "patch view (no final gather) against the same reference: "
$dr compare "$out/patches_view.exr" "$ref" --overwrite
if [ "${DIFFRAD_UPDATE_DOCS:-0}" = 1 ] && [ "$name" = cornell_box ]; then
  mkdir -p docs
  cp "$out/radiosity.png" docs/cornell_radiosity.png
  cp "${ref%.exr}.png" docs/cornell_reference.png
  cp "$out/error.png" docs/cornell_error.png
  echo "updated the README images in docs/"
fi
