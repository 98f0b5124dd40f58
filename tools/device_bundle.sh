#!/usr/bin/env bash
# Packs warp-lang for the GPU machine (which has no registry) into two ignored chunks, .devx1 and .devx2,
# of at most 56 MiB each: the wheel unpacked and re-packed with xz (149 MB -> ~106 MB), so the bundle
# travels in two device calls instead of the four of ../shared/device/prepare.sh. The benchmarks and the
# CUDA tests need no usd-core. Optionally also the Newton wheel for the peer comparison (.whl, ~8 MB).
#
#     bash tools/device_bundle.sh [--newton]
#
# On the device, one call each:
#     carry .devx1:  mkdir -p /tmp/devparts && cp .devx1/part0 /tmp/devparts/
#     carry .devx2:  bash .devx2/unpack.sh && export PYTHONPATH=$PWD:/tmp/site && YOUR COMMAND
# (add .whl to the second call's carry with --newton; unpack.sh installs it too).
set -euo pipefail
root=$(git rev-parse --show-toplevel)
cd "$root"
grep -qx '/.dev\*/' .git/info/exclude 2>/dev/null || echo '/.dev*/' >> .git/info/exclude
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_34_x86_64 -d "$tmp/whl" "warp-lang==${WARP_VERSION:-1.19.0}"
mkdir -p "$tmp/site"
python3 -m zipfile -e "$tmp"/whl/warp_lang-*.whl "$tmp/site"
tar -C "$tmp/site" -cf - . | xz -T0 -6 > "$tmp/site.tar.xz"
rm -rf .devx1 .devx2
mkdir -p .devx1 .devx2
split -b 56M -d -a 1 "$tmp/site.tar.xz" "$tmp/part"
[ -f "$tmp/part2" ] && { echo "the xz bundle needs more than two chunks"; exit 1; }
mv "$tmp/part0" .devx1/ && mv "$tmp/part1" .devx2/
cat > .devx2/unpack.sh <<'EOS'
#!/usr/bin/env bash
# On the GPU machine, after .devx1's part0 was copied to /tmp/devparts: warp-lang into /tmp/site
# (and the Newton wheel of .whl/, where the call carried it).
set -euo pipefail
here=$(dirname "$0")
[ -f /tmp/devparts/part0 ] || { echo "unpack: /tmp/devparts/part0 missing (a bare machine? copy .devx1 again)"; exit 1; }
mkdir -p /tmp/site
cat /tmp/devparts/part0 "$here/part1" | xz -d | tar -xf - -C /tmp/site
if ls .whl/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl
fi
echo "unpacked into /tmp/site: $(ls /tmp/site | tr '\n' ' ')"
EOS
if [ "${1:-}" = "--newton" ]; then
  grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
  rm -rf .whl && python3 -m pip download -q --no-deps --only-binary=:all: -d .whl "newton==${NEWTON_VERSION:-1.8.0}"
fi
du -sh .devx1 .devx2 ${1:+.whl}
