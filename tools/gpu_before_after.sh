#!/usr/bin/env bash
# Before/after on one GPU card, in one device call: the 65^3 and 129^3 step times of this tree and of an earlier one
# (lattice, then fused), the CUDA step-path and contact-property tests of this tree. Results in $OUT/res.tgz, saved
# after every step, so a machine taken back mid-call still leaves what finished.
#
# Here, first:   WARP_VERSION=1.20.1 bash tools/device_bundle.sh; rm -rf .devbase && mkdir .devbase && git archive REV | tar -x -C .devbase
# Device call 1: carry .devx1:  mkdir -p /tmp/devparts && cp .devx1/part0 /tmp/devparts/
# Device call 2: carry .devx2, .devbase:  bash tools/gpu_before_after.sh
set -u
bash .devx2/unpack.sh || exit 1
export PYTHONUNBUFFERED=1
NEW=$PWD; BASE=$PWD/.devbase; R=/tmp/r; mkdir -p $R
save() { tar czf $OUT/res.tgz -C $R . ; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $R/gpu.txt
bl() {  # version path sizes tag
  local d=$NEW; [ $1 = base ] && d=$BASE
  (cd $d && PYTHONPATH=$d:/tmp/site timeout 55 python3 tools/bench_lattice.py --device cuda:0 --path $2 --sizes $3 \
     --min-seconds 0.3 --out $R/bl_$2_$1_$4.json > /tmp/bl_$2_$1_$4.txt 2>&1); echo "$1 $2 $4 rc $?"
  grep -v "^Module\|^Warp" /tmp/bl_$2_$1_$4.txt | tail -3; save
}
bl new lattice 65,129 1; bl base lattice 65,129 1

PYTHONPATH=$NEW:/tmp/site WARP_RHEO_TEST_DEVICES=cpu,cuda:0 timeout 100 python3 -m pytest -q -x -p no:cacheprovider \
  tests/test_step_paths.py -k "cuda" > $R/tests_cuda.txt 2>&1
echo "cuda tests rc $?"; tail -3 $R/tests_cuda.txt; save
PYTHONPATH=$NEW:/tmp/site WARP_RHEO_TEST_DEVICES=cpu,cuda:0 timeout 80 python3 -m pytest -q -p no:cacheprovider \
  tests/test_contact_properties.py -k "cuda" > $R/tests_contact_cuda.txt 2>&1
echo "contact cuda tests rc $?"; tail -3 $R/tests_contact_cuda.txt; save
bl new fused 65,129 1; bl base fused 65,129 1
