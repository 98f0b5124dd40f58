#!/usr/bin/env bash
# Round 2's GPU measurements in one device call (after .devx1's part0 was copied, see tools/device_bundle.sh),
# most wanted first, each step skipped once BUDGET seconds (default 560) have gone: the CUDA tests of the contact
# rules, the tools, the objects and cutting; the before/after step times of this tree and an earlier one (.devbase) at
# 65^3 and 129^3 (lattice); the mesh-object benchmark (a ~2 M-cell organ against a box of the same cells); every
# example scene through the CLI; the cutting overhead; the fused before/after; the CUDA step-path tests. Results in $OUT/res.tgz, saved after every step. Carry: .devx2, .devbase, .whl.
set -u
T0=$(date +%s); BUDGET=${BUDGET:-560}
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }
bash .devx2/unpack.sh || exit 1
export PYTHONUNBUFFERED=1
NEW=$PWD; BASE=$PWD/.devbase; R=/tmp/r; mkdir -p $R
save() { tar czf $OUT/res.tgz -C $R . ; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $R/gpu.txt
t() {  # name timeout files... : CUDA tests
  local name=$1 to=$2; shift 2
  [ $(left) -gt 20 ] || { echo "skip tests $name"; return; }; [ $to -gt $(left) ] && to=$(left)
  PYTHONPATH=$NEW:/tmp/site WARP_RHEO_TEST_DEVICES=cuda:0 timeout $to python3 -m pytest -q -p no:cacheprovider "$@" \
    > $R/tests_$name.txt 2>&1; echo "tests $name rc $?"; tail -2 $R/tests_$name.txt; save
}
bl() {  # version path sizes
  [ $(left) -gt 60 ] || { echo "skip bl $1 $2"; return; }
  local d=$NEW; [ $1 = base ] && d=$BASE
  (cd $d && PYTHONPATH=$d:/tmp/site timeout 55 python3 tools/bench_lattice.py --device cuda:0 --path $2 --sizes $3 \
     --min-seconds 0.3 --out $R/bl_$2_$1.json > /tmp/bl_$2_$1.txt 2>&1); echo "$1 $2 rc $?"
  grep -v "^Module\|^Warp" /tmp/bl_$2_$1.txt | tail -3; save
}
tile() {  # sizes extra-args...: the tile path's per-kernel times and bytes next to the lattice path's (issue 19)
  [ $(left) -gt 60 ] || { echo "skip tile $1"; return; }
  local sizes=$1 tag=$2; shift 2
  for p in lattice tile; do
    PYTHONPATH=$NEW:/tmp/site timeout 55 python3 tools/bench_lattice.py --device cuda:0 --path $p --sizes $sizes \
      --kernels --min-seconds 0.3 "$@" --out $R/blk_${p}_$tag.json > /tmp/blk_${p}_$tag.txt 2>&1
    echo "kernels $p $tag rc $?"; grep -v "^Module\|^Warp" /tmp/blk_${p}_$tag.txt | tail -4
  done; save
}
if [ -n "${QUICK:-}" ]; then  # a short call: what closes issues 16 and 14 first, then the other CUDA tests
  t props 110 tests/test_contact_properties.py -k "cuda or CUDA or gpu"
  bl new lattice 65,129; bl base lattice 65,129
  tile 65,129 default
  t rest 150 tests/test_tools.py tests/test_mesh_objects.py tests/test_objects.py tests/test_cutting.py \
    tests/test_cut_surface.py tests/test_box_tool.py tests/test_mask_lattice.py tests/test_tile_path.py \
    -k "cuda or CUDA or gpu"
  exit 0
fi
NEWTESTS=$(ls tests/test_tile_path.py tests/test_box_tool.py tests/test_mask_lattice.py tests/test_blade_keys.py tests/test_haptic_cut.py \
  tests/test_cut_surface.py tests/test_persistent.py 2>/dev/null)
t contact 150 tests/test_contact_properties.py tests/test_tools.py tests/test_mesh_objects.py tests/test_objects.py \
  tests/test_shapes.py tests/test_cutting.py $NEWTESTS -k "cuda or CUDA or gpu"
bl new lattice 65,129; bl base lattice 65,129
tile 65,129 default
if [ $(left) -gt 80 ]; then
  PYTHONPATH=$NEW:/tmp/site timeout $(( $(left) - 10 )) python3 tools/bench_shapes.py --device cuda:0 \
    --organ-cells ${ORGAN_CELLS:-210} --out $R/bench_shapes_gpu.json > $R/bench_shapes.txt 2>&1
  echo "shapes rc $?"; tail -5 $R/bench_shapes.txt; save
fi
# each example scene as a user runs it, on the GPU (the CLI's own line: steps, rate)
for sc in paper_sphere_drop organ_drop torus_drop pudding_drop stack_drop capsule_drop box_drop cut_box column_collapse; do
  [ $(left) -gt 30 ] || break; [ -f scenes/$sc.toml ] || continue
  PYTHONPATH=$NEW:/tmp/site timeout 25 python3 -m warp_rheo run scenes/$sc.toml --device cuda:0 --quiet \
    --out /tmp/run_$sc > $R/run_$sc.txt 2>&1; echo "run $sc rc $? $(tail -1 $R/run_$sc.txt)"
  cp /tmp/run_$sc/summary.json $R/run_$sc.summary.json 2>/dev/null
done; save
if [ $(left) -gt 70 ]; then
  PYTHONPATH=$NEW:/tmp/site timeout 60 python3 tools/bench_cut.py --device cuda:0 --sizes 17 33 65 --rounds 5 \
    --out $R/bench_cut_gpu.json > $R/bench_cut.txt 2>&1; echo "cut rc $?"; tail -5 $R/bench_cut.txt; save
fi
bl new fused 65,129; bl base fused 65,129
t paths 120 tests/test_step_paths.py -k cuda
tile 129 r168 --max-registers 168; tile 129 8x8 --tile 8,8,16
