#!/usr/bin/env bash
# The persistent path's GPU checks and figures (issue 19), each step under its own time limit (~2 minutes), so that
# a machine taken back mid-call still leaves what finished.
#
#     bash tools/gpu_persistent.sh OUTDIR [DEVICE [STEP ...]]
#
# Steps: tests_equal tests_rest paper paper_untextured sweep1024 sweep16384 sweep16384b (default: all; at most
# about 17 minutes in all, so a session runs them in groups under the 600 s of a call, e.g.
# "tests_equal tests_rest paper", then "paper_untextured sweep1024 sweep16384", then "sweep16384b"). Writes OUTDIR/<step>.txt and the benchmarks' JSON. Run from the
# repository root with warp-lang importable (e.g. PYTHONPATH=$PWD:/tmp/site after tools/device_bundle.sh).
set -u
out=${1:?usage: gpu_persistent.sh OUTDIR [DEVICE [STEP ...]]}
dev=${2:-cuda:0}
shift $(($# < 2 ? $# : 2))
wanted=" ${*:-tests_equal tests_rest paper paper_untextured sweep1024 sweep16384 sweep16384b} "
mkdir -p "$out"
export PYTHONUNBUFFERED=1
step() {
    local name=$1 limit=$2
    shift 2
    [[ $wanted == *" $name "* ]] || return 0
    timeout "$limit" "$@" >"$out/$name.txt" 2>&1
    echo "== $name (rc $?)"
    grep -v "^Module" "$out/$name.txt" | tail -n 14
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
T="env WARP_RHEO_TEST_DEVICES=$dev python3 -m pytest -q -x -p no:cacheprovider tests/test_persistent.py"
# float64 equality with the fused path on the GPU (the default layouts: 256 lanes a world; 64 x 2 for 280 worlds)
step tests_equal 150 $T -k "matches or batched"
step tests_rest 150 $T -k "not (matches or batched)"
B="python3 tools/bench_persistent.py --device $dev --seconds 1"
step paper 150 $B --worlds 1 --layouts 256x1,512x1,1024x1,256x1s,512x1s --check-float64 \
    --out "$out/bench_persistent_paper.json"
step paper_untextured 120 $B --worlds 1 --layouts 128x1,256x1,512x1,256x1s,512x1s --untextured \
    --out "$out/bench_persistent_paper_untextured.json"
step sweep1024 150 $B --worlds 1024 --paths fused,lattice,persistent --layouts 32x2,64x2,128x1,32x2s,64x2s,128x1s \
    --out "$out/bench_persistent_sweep1024.json"
step sweep16384 150 $B --worlds 16384 --paths fused,lattice,persistent --layouts 64x2,64x2s \
    --out "$out/bench_persistent_sweep16384.json"
step sweep16384b 150 $B --worlds 16384 --paths persistent --layouts 32x4,32x4s,128x1s \
    --out "$out/bench_persistent_sweep16384b.json"
