#!/usr/bin/env bash
# Round 2's second GPU call, on the machine gpu_round2.sh warmed (warp-lang and the wheels already in /tmp/site):
# issue 19's figures and the CUDA tests of this session's additions, most wanted first, each step skipped once
# BUDGET seconds (default 560) have gone. Results in $OUT/res3.tgz, saved after every step. Carry: nothing extra
# (the tree; /tmp/site stays from the previous call while the machine is warm).
set -u
T0=$(date +%s); BUDGET=${BUDGET:-560}
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }
[ -d /tmp/site/warp ] || { echo "no /tmp/site/warp: a bare machine (run device_bundle's two calls first)"; exit 1; }
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:/tmp/site
R=/tmp/r3; mkdir -p $R
save() { tar czf $OUT/res3.tgz -C $R . ; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $R/gpu.txt
t() {  # name timeout files... : CUDA tests
  local name=$1 to=$2; shift 2
  [ $(left) -gt 20 ] || { echo "skip tests $name"; return; }; [ $to -gt $(left) ] && to=$(left)
  WARP_RHEO_TEST_DEVICES=cuda:0 timeout $to python3 -m pytest -q -p no:cacheprovider "$@" \
    > $R/tests_$name.txt 2>&1; echo "tests $name rc $?"; tail -2 $R/tests_$name.txt; save
}
step() {  # name timeout command... : a benchmark or a run, its output kept
  local name=$1 to=$2; shift 2
  [ $(left) -gt $(( to / 2 )) ] || { echo "skip $name"; return; }; [ $to -gt $(left) ] && to=$(left)
  timeout $to "$@" > $R/$name.txt 2>&1; echo "$name rc $?"; grep -v "^Module\|^Warp\|^   " $R/$name.txt | tail -4; save
}
step haptic33 40 python3 -m warp_rheo haptic scenes/haptic_poke.toml --device cuda:0 --quiet --no-compare \
  --set "object.points_per_side=[33,33,33]" --set object.spacing=0.09375 --set object.mass=16637 \
  --duration 5 --out /tmp/h33
cp /tmp/h33/haptic_summary.json $R/haptic33_summary.json 2>/dev/null; save
# the persistent path (issue 19): float64 equality with fused on the GPU, the paper scene, 16,384 worlds
if [ $(left) -gt 200 ]; then
  bash tools/gpu_persistent.sh $R/persist cuda:0 tests_equal paper sweep16384; save
fi
step newton 200 python3 tools/bench_lattice.py --device cuda:0 --path lattice --sizes 65,129 --newton \
  --newton-timeout 120 --min-seconds 0.3 --out $R/bench_lattice_newton_gpu.json
step shapes_lattice 120 python3 tools/bench_shapes.py --device cuda:0 --organ-cells ${ORGAN_CELLS:-210} \
  --out $R/bench_shapes_gpu3.json
# the lean box lattice (issue 19, docs/performance.md "Memory"): bytes a point and step time of large lattices, then
# the largest cube that fits an 80 GB card (705^3 float32, 350 M points: ~43 GB on the card, ~16 GB of host)
step lean257 120 python3 tools/bench_lattice.py --device cuda:0 --path lattice --sizes 257,513 --min-seconds 0.3 \
  --out $R/bench_lattice_lean.json
step largest 300 python3 tools/bench_lattice.py --device cuda:0 --path lattice --sizes 705 --min-seconds 0.3 \
  --out $R/bench_lattice_largest.json
