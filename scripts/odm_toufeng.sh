#!/usr/bin/env bash
# The same commands as the demo, on real data: the odm-toufeng drone survey (../shared/data/odm-toufeng,
# see its README): one 1368x912 photo ~86 m above the ground, ~30 deg off nadir, looking west, against
# a 0.8 m DSM mesh textured from three other photos of the survey; GPS prior 2.4 m off; no roads.
#
#   scripts/odm_toufeng.sh [OUT]          # default OUT=out/odm-toufeng
#
# Map: the "drone" preset (`meshloc presets drone`: a grid sampler 20 m apart, 80 m above the ground under
# each point, pitch -60 deg, 8 yaws) with the query's field of view at 1/4 of its resolution. Then the full ablation grid
# (every initialization x sift / xfeat-lighterglue, the oracle and the 3-round re-render rows).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data/odm-toufeng}
OUT=${1:-out/odm-toufeng}
PY=${PY:-.venv/bin/python}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}  # see scripts/demo.py: spinning OpenMP threads on shared cores
[ -d "$DATA" ] || { echo "error: $DATA not found (the shared data folder next to the checkout)" >&2; exit 2; }

# 1368x912, f 865.0 -> /4: 342x228, f 216.25; VLAD input must be a multiple of 8
$PY -m meshloc.cli map build --dataset "$DATA" --out "$OUT/map" --resume --preset drone \
  --camera "PINHOLE 342 228 216.2514065 216.2514065 171.0 114.0" \
  --descriptor vlad-xfeat --descriptor-opt n_clusters=32 --descriptor-opt pca_dim=128 \
  --descriptor-opt "input_size=[336,224]" --fit-views 256

$PY -m meshloc.cli ablate --map "$OUT/map" --dataset "$DATA" --out "$OUT/ablation" \
  --strategies gfr,gfr-lfr,snn-lfr,gfr-snnr-lfr --matchers sift,xfeat-lighterglue \
  --oracle --iterations-row 3

$PY -m meshloc.cli evaluate --dataset "$DATA" --results "$OUT/ablation/runs/gfr-snnr-lfr__xfeat-lighterglue"
echo "report: $OUT/ablation/report.html"
