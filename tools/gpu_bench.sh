#!/usr/bin/env bash
# Every GPU figure of the performance issue in one call, each step under its own time limit, so that a machine
# taken back mid-call still leaves what finished.
#
#     bash tools/gpu_bench.sh OUTDIR [DEVICE [STEP ...]]
#
# Steps: diag layout blocks segments lattice large profile fused tests paper sweep sweep_fused newton (default: all).
# The limits add up to more than one device call allows (600 s), so a session runs them in groups, e.g.
# "diag layout lattice fused", then "segments profile blocks large", then
# "tests paper sweep sweep_fused", then "newton". Writes OUTDIR/<step>.txt and the benchmarks' JSON / PNG. Kernels compile
# in seconds (no adjoints), so the limits are mostly run time. Newton runs in a child process with its own
# limit (its first use compiles every Newton module).
set -u
out=${1:?usage: gpu_bench.sh OUTDIR [DEVICE]}
dev=${2:-cuda:0}
shift $(($# < 2 ? $# : 2))
wanted=" ${*:-diag layout blocks segments lattice large profile fused tests paper sweep sweep_fused newton} "
mkdir -p "$out"
step() {
    local name=$1 limit=$2
    shift 2
    [[ $wanted == *" $name "* ]] || return 0
    timeout "$limit" "$@" >"$out/$name.txt" 2>&1
    echo "== $name (rc $?)"
    grep -v "^Module" "$out/$name.txt" | tail -n 12
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
step diag 120 python3 tools/lattice_diag.py --device "$dev" --n 129 --out "$out/lattice_diag_129.json"
step layout 60 python3 tools/bench_point_layout.py --device "$dev" --out "$out/point_layout.json"
step blocks 60 python3 tools/paper_block_dim.py --device "$dev"
P="python3 tools/profile_step.py --device $dev"
step segments 150 bash -c "for L in 1 2 4 8 16 32; do $P --n 129 --path lattice --segment \$L \
    --out $out/profile_129_lattice_segment\$L.json; done"
B="python3 tools/bench_lattice.py --device $dev --min-seconds 0.3"
step lattice 150 $B --path lattice --sizes 6,17,33,65,129 --out "$out/bench_lattice_gpu_lattice.json"
step large 200 $B --path lattice --sizes 193,257 --out "$out/bench_lattice_gpu_lattice_large.json"
step profile 90 bash -c "\
    $P --n 129 --path fused --out $out/profile_129_fused.json; $P --paper --out $out/profile_paper_fused.json; \
    $P --paper --path lattice --out $out/profile_paper_lattice.json"
step fused 180 $B --path fused --sizes 6,17,33,65,129 --out "$out/bench_lattice_gpu_fused.json"
step tests 240 python3 -m pytest -q -x tests/test_step_paths.py -k cuda
step paper 150 python3 tools/bench_paper.py --device "$dev" --paths fused,lattice --seconds 1 \
    --out "$out/bench_paper_gpu.json"
step sweep 100 python3 tools/bench_sweep.py --device "$dev" --worlds 256,4096,16384 --path lattice \
    --out "$out/bench_sweep_gpu_lattice.json"
step sweep_fused 100 python3 tools/bench_sweep.py --device "$dev" --worlds 256,4096,16384 --path fused \
    --out "$out/bench_sweep_gpu_fused.json"
step newton 400 $B --path lattice --sizes 65 --newton --newton-timeout 380 --out "$out/bench_lattice_gpu_newton.json"
