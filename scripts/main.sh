#!/usr/bin/env bash
# The main job: set up, solve and render the default scene (the Cornell box), path-trace a
# reference of the same file, and report the error, then re-render the solution with a final
# gather and report its error too. Outputs go to out/cornell_box/.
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
echo -n "error against the ${spp}-spp path-traced reference: "
$dr compare "$out/radiosity.exr" "$ref" --error-image "$out/error.png" --overwrite
# The same solution with a final gather (16 rays at 16 spp): a new render, no new solve.
$dr render "$out" --out "$out/final_gather.exr" --final-gather 16 --spp 16 --overwrite --quiet
echo "final gather:    $out/final_gather.png ($out/final_gather.exr)"
echo -n "final gather against the same reference: "
$dr compare "$out/final_gather.exr" "$ref" --overwrite
if [ "${DIFFRAD_UPDATE_DOCS:-0}" = 1 ] && [ "$name" = cornell_box ]; then
  mkdir -p docs
  cp "$out/radiosity.png" docs/cornell_radiosity.png
  cp "${ref%.exr}.png" docs/cornell_reference.png
  cp "$out/error.png" docs/cornell_error.png
  echo "updated the README images in docs/"
fi
