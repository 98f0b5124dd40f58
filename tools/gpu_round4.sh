#!/usr/bin/env bash
# The GPU measurements and CUDA tests the open issues (18 shapes, 19 performance, 21 cutting) still need, in two
# device calls on one warm machine after tools/device_bundle.sh's first chunk was copied (call 1, carry .devx1:
# `mkdir -p /tmp/devparts && cp .devx1/part0 /tmp/devparts/`). Each step is skipped once BUDGET seconds (default
# 560) have gone, most wanted first; the results are saved after every step.
#
#     CALL=a bash tools/gpu_round4.sh   # carry .devx2 and .whl: unpacks Warp (+ trimesh, newton) into /tmp/site;
#                                       # CUDA tests of cutting, tile vs lattice at 129^3 per kernel, the cutting
#                                       # overhead, the 2 M-cell organ, every example scene through the CLI
#     CALL=b bash tools/gpu_round4.sh   # no carry (the machine warm): the persistent path (float64 equality, the
#                                       # paper scene, 16,384 worlds), CUDA tests of shapes and tools, Newton from
#                                       # arrays at 65^3/129^3, haptics at 33^3, the lean 257^3/513^3, the largest
#
# Results: $OUT/res_a.tgz or $OUT/res_b.tgz (a folder of logs and JSON).
set -u
CALL=${CALL:?CALL=a or CALL=b}
T0=$(date +%s); BUDGET=${BUDGET:-560}
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }
if [ "$CALL" = a ]; then
  bash .devx2/unpack.sh || exit 1
else
  [ -d /tmp/site/warp ] || { echo "no /tmp/site/warp: a bare machine (run call 1 and CALL=a first)"; exit 1; }
fi
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:/tmp/site
R=/tmp/r4$CALL; mkdir -p $R
save() { tar czf $OUT/res_$CALL.tgz -C $R . ; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $R/gpu.txt
tests() {  # name timeout files... : the CUDA cases of those test files
  local name=$1 to=$2; shift 2
  [ $(left) -gt 20 ] || { echo "skip tests $name"; return; }; [ $to -gt $(left) ] && to=$(left)
  WARP_RHEO_TEST_DEVICES=cuda:0 timeout $to python3 -m pytest -q -p no:cacheprovider "$@" -k "cuda or CUDA or gpu" \
    > $R/tests_$name.txt 2>&1; echo "tests $name rc $?"; tail -2 $R/tests_$name.txt; save
}
step() {  # name timeout command... : a benchmark or a run, its output kept
  local name=$1 to=$2; shift 2
  [ $(left) -gt $(( to / 2 )) ] || { echo "skip $name"; return; }; [ $to -gt $(left) ] && to=$(left)
  timeout $to "$@" > $R/$name.txt 2>&1; echo "$name rc $?"; grep -v "^Module\|^Warp\|^   " $R/$name.txt | tail -4; save
}
if [ "$CALL" = a ]; then
  # issue 21's figure first (the cutting overhead from the paper box up), then CPU/GPU agreement of cutting
  step cut 70 python3 tools/bench_cut.py --device cuda:0 --sizes 6 17 33 65 --rounds 5 --out $R/bench_cut_gpu.json
  tests cut 150 tests/test_cutting.py tests/test_fragment_contact.py tests/test_cut_surface.py \
    tests/test_blade_keys.py tests/test_haptic_cut.py
  # issue 19's first row: the lattice and tile paths at 129^3, per kernel, with the bytes they move
  for p in lattice tile; do
    step kernels_$p 60 python3 tools/bench_lattice.py --device cuda:0 --path $p --sizes 65,129 --kernels \
      --min-seconds 0.3 --out $R/bench_lattice_kernels_$p.json
  done
  # the persistent path on the paper scene (issue 19's second row), before the longer steps
  [ $(left) -gt 150 ] && { bash tools/gpu_persistent.sh $R/persist cuda:0 paper; save; }
  step organ 130 python3 tools/bench_shapes.py --device cuda:0 --organ-cells ${ORGAN_CELLS:-210} \
    --out $R/bench_shapes_gpu.json
  step cut_sphere 50 python3 tools/bench_cut.py --device cuda:0 --sizes 17 33 --rounds 5 --sphere \
    --out $R/bench_cut_sphere_gpu.json
  tests tile 90 tests/test_tile_path.py
  # each example scene as a user runs it, on the GPU (the CLI's own line: steps, rate)
  for sc in paper_sphere_drop organ_drop torus_drop pudding_drop stack_drop capsule_drop box_drop cut_box \
      column_collapse; do
    [ -f scenes/$sc.toml ] || continue
    step run_$sc 30 python3 -m warp_rheo run scenes/$sc.toml --device cuda:0 --quiet --out /tmp/run_$sc
    cp /tmp/run_$sc/summary.json $R/run_$sc.summary.json 2>/dev/null
  done; save
  step tile_r168 60 python3 tools/bench_lattice.py --device cuda:0 --path tile --sizes 129 --kernels \
    --max-registers 168 --min-seconds 0.3 --out $R/bench_lattice_kernels_tile_r168.json
  step tile_8x8 60 python3 tools/bench_lattice.py --device cuda:0 --path tile --sizes 129 --kernels --tile 8,8,16 \
    --min-seconds 0.3 --out $R/bench_lattice_kernels_tile_8x8.json
else
  # the persistent path (19): float64 equality with the fused path on the GPU, the paper scene, 16,384 worlds
  [ $(left) -gt 200 ] && { bash tools/gpu_persistent.sh $R/persist cuda:0 tests_equal sweep16384; save; }
  tests shapes 120 tests/test_shapes.py tests/test_mesh_objects.py tests/test_objects.py tests/test_box_tool.py \
    tests/test_mask_lattice.py
  step newton 200 python3 tools/bench_lattice.py --device cuda:0 --path lattice --sizes 65,129 --newton \
    --newton-timeout 120 --min-seconds 0.3 --out $R/bench_lattice_newton_gpu.json
  step haptic33 40 python3 -m warp_rheo haptic scenes/haptic_poke.toml --device cuda:0 --quiet --no-compare \
    --set "object.points_per_side=[33,33,33]" --set object.spacing=0.09375 --set object.mass=16637 \
    --duration 5 --out /tmp/h33
  cp /tmp/h33/haptic_summary.json $R/haptic33_summary.json 2>/dev/null; save
  step lean 120 python3 tools/bench_lattice.py --device cuda:0 --path lattice --sizes 257,513 --min-seconds 0.3 \
    --out $R/bench_lattice_lean.json
  step largest 300 python3 tools/bench_lattice.py --device cuda:0 --path lattice --sizes 705 --min-seconds 0.3 \
    --out $R/bench_lattice_largest.json
fi
echo "done in $(( $(date +%s) - T0 )) s"
