#!/usr/bin/env bash
# GPU smoke check: every learned method of latentbench trained, filtered and run in closed loop
# on a CUDA device and on the CPU, in one call, timings side by side and results compared.
#
# Run from the repository root on a machine with a GPU and a CUDA build of torch (`make install`
# takes the CPU wheel; install a CUDA one into .venv first):
#     bash bench/gpu_smoke.sh [OUT]            (default OUT: /tmp/latentbench-gpu-smoke)
# Environment: PY (default .venv/bin/python), DEVICE (default cuda; DEVICE=cpu runs both sides on
# the CPU, which checks the script itself), METHODS (default ae-kf,sindy-ae,nfpf,cnfpf).
#
# Steps (bench/gpu_smoke_check.py reads their files, prints the tables and sets the exit status):
#   1. collect the quick dataset with the raster renderer on the CPU (the reference) and on the
#      device: the share of pixels that differ (float rounding may move one by a grey level);
#   2. `compare --preset quick` of METHODS, seed 0, 2 control episodes, once per device: every
#      run must be ok on both; fit, filter and control times side by side (training on another
#      device sums its floats in another order, so the trained models differ: their R^2 are
#      printed side by side, not checked);
#   3. one ae-kf and one NFPF model trained on the device (short budgets), filtered on both
#      devices with `compare --checkpoint`: ae-kf's exact Kalman filter must agree within float
#      tolerance (1e-4), NFPF's particle filter (its random streams are per device) within 0.03.
set -euo pipefail
PY=${PY:-.venv/bin/python}
DEVICE=${DEVICE:-cuda}
METHODS=${METHODS:-ae-kf,sindy-ae,nfpf,cnfpf}
OUT=$(realpath -m "${1:-/tmp/latentbench-gpu-smoke}")  # before the cd below
LB=("$PY" -m latentbench)
cd "$(dirname "$0")/.."

"$PY" - "$DEVICE" <<'EOF'
import sys, torch
dev = sys.argv[1]
if dev != "cpu" and not torch.cuda.is_available():
    sys.exit(f"gpu_smoke: no CUDA device visible to torch {torch.__version__} (a CPU build?)")
print(f"torch {torch.__version__}, device {dev}"
      + (f": {torch.cuda.get_device_name(0)}" if dev != "cpu" else ""))
EOF
rm -rf "$OUT" && mkdir -p "$OUT"
timed() {  # timed NAME CMD...: run CMD, append "NAME seconds" to $OUT/times.txt
    local name=$1 t0 t1
    shift
    t0=$(date +%s.%N)
    "$@"
    t1=$(date +%s.%N)
    awk -v n="$name" -v a="$t0" -v b="$t1" 'BEGIN { printf "%s %.3f\n", n, b - a }' >> "$OUT/times.txt"
}

for dev in cpu "$DEVICE"; do
    timed "collect-$dev" "${LB[@]}" collect --preset quick --device "$dev" --out "$OUT/quick-$dev.h5" --force
done
for dev in cpu "$DEVICE"; do
    timed "compare-$dev" "${LB[@]}" compare --data "$OUT/quick-cpu.h5" --preset quick \
        --methods "$METHODS" --seeds 0 --control 2 --device "$dev" --out "$OUT/compare-$dev" \
        --force --quiet
done
timed "train-ae-kf-$DEVICE" "${LB[@]}" train ae-kf --data "$OUT/quick-cpu.h5" --epochs 2 \
    --device "$DEVICE" --out "$OUT/ae-kf.pt"
timed "train-nfpf-$DEVICE" "${LB[@]}" train nfpf --data "$OUT/quick-cpu.h5" --ae-epochs 2 \
    --base-steps 200 --flow-steps 200 --device "$DEVICE" --out "$OUT/nfpf.pt"
for dev in cpu "$DEVICE"; do
    timed "filter-$dev" "${LB[@]}" compare --data "$OUT/quick-cpu.h5" --preset quick \
        --methods ae-kf,nfpf --seeds 0 --control 0 --device "$dev" --out "$OUT/filter-$dev" \
        --checkpoint "ae-kf=$OUT/ae-kf.pt" --checkpoint "nfpf=$OUT/nfpf.pt" --force --quiet
done
"$PY" bench/gpu_smoke_check.py "$OUT" "$DEVICE"
