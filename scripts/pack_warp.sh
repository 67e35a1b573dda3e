#!/usr/bin/env bash
# warp-lang for the GPU machine in two device calls instead of three or four.
#
# ../shared/device/fetch-warp.sh leaves warp-lang's wheel in three parts (.warp/a/p1, .warp/b/p2,
# .warp/c/p3: 149 MB); with the project tree (~6 MB) and the other wheels (.whl, ~22 MB) the
# 64 MiB a call may carry then needs four calls. A CUDA training run does not need the wheel's
# CPU JIT (bin/warp-clang.so, 69 MB: Warp loads it only if present and compiles CUDA kernels with
# the NVRTC inside bin/warp.so), its examples or its tests; what is left, as an xz tarball, is
# ~79 MB, in two parts:
#   .warp/slim/a/x00 (sized to travel beside .whl and the tree), .warp/slim/b/x01 + sha256.
# Here, in the project root (~3 min on 2 cores):   bash scripts/pack_warp.sh
# Then, back to back on one warm machine:
#   call 1: carry [".whl", ".warp/slim/a"]: <the usual .whl install line>; mkdir -p /tmp/wp && cp .warp/slim/a/x00 /tmp/wp/
#   call 2: carry [".warp/slim/b"]: bash scripts/pack_warp.sh --install && export PYTHONPATH=/tmp/site
# (--install joins the parts, checks the hash and unpacks into /tmp/site, next to the wheels.)
# `bash scripts/pack_warp.sh --check [WHEEL_FOLDER]` says whether call 1 still fits (session 12:
# the tree had grown by ~0.6 MB since the parts were cut, so call 1 with .whl did not).
set -euo pipefail
# Bytes the device tool carries of the project tree (tracked + untracked, not ignored).
tree_bytes() { git ls-files -co --exclude-standard -z | xargs -0 du -cb 2>/dev/null | tail -n 1 | cut -f1; }
same_hash() { [ "$(sha256sum "$1" | cut -d' ' -f1)" = "$(cat "$2")" ]; }
if [ "${1:-}" = "--install" ]; then
  for p in /tmp/wp/x00 .warp/slim/b/x01 .warp/slim/b/sha256; do
    [ -f "$p" ] || { echo "pack_warp: $p missing (call 1 copies x00 to /tmp/wp; call 2 carries .warp/slim/b)" >&2; exit 2; }
  done
  cat /tmp/wp/x00 .warp/slim/b/x01 > /tmp/wp/warp.tar.xz
  same_hash /tmp/wp/warp.tar.xz .warp/slim/b/sha256 \
    || { echo "pack_warp: hash mismatch (were both parts sent to the same machine?)" >&2; exit 4; }
  mkdir -p /tmp/site
  python3 -c "import tarfile; tarfile.open('/tmp/wp/warp.tar.xz', 'r:xz').extractall('/tmp/site', filter='data')"
  echo "warp unpacked into /tmp/site"
  exit 0
fi
root=$(git rev-parse --show-toplevel); cd "$root"
if [ "${1:-}" = "--check" ]; then   # does call 1 still fit 64 MiB? (the tree grows with commits)
  wheels=${2:-.whl}
  tree=$(tree_bytes)
  total=$((tree + $(du -sb "$wheels" | cut -f1) + $(du -b .warp/slim/a/x00 | cut -f1)))
  echo "call 1 carries $total bytes (tree $tree + $wheels + .warp/slim/a) of 67108864"
  [ "$total" -le 67108864 ] && exit 0
  echo "too much: rerun bash scripts/pack_warp.sh (resizes the parts), or carry a copy of .whl" \
       "without pyopengl (rendering only, not needed to train) and name it: --check <that folder>" >&2
  exit 1
fi
for p in .warp/a/p1 .warp/b/p2 .warp/c/p3; do
  [ -f "$p" ] || { echo "pack_warp: $p missing: run ../shared/device/fetch-warp.sh first" >&2; exit 2; }
done
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
cat .warp/a/p1 .warp/b/p2 .warp/c/p3 > "$tmp/w.whl"
same_hash "$tmp/w.whl" .warp/c/sha256 || { echo "pack_warp: wheel hash mismatch" >&2; exit 4; }
python3 -c "import zipfile, sys; zipfile.ZipFile(sys.argv[1]).extractall(sys.argv[2])" "$tmp/w.whl" "$tmp/x"
rm -rf "$tmp/x/warp/examples" "$tmp/x/warp/tests" "$tmp/x/warp/bin/warp-clang.so"
echo "packing $(du -sh "$tmp/x" | cut -f1) with xz -9e ..."
(cd "$tmp/x" && tar cf - warp warp_lang-*.dist-info | xz -9e -T0 > "$tmp/warp.tar.xz")
# Part 1 fills what call 1 leaves: 64 MiB minus the tree, .whl and a 1 MB margin.
tree=$(tree_bytes)
whl=$(du -sb .whl 2>/dev/null | cut -f1 || true)
first=$((67108864 - tree - ${whl:-0} - 1000000))
rm -rf .warp/slim && mkdir -p .warp/slim/a .warp/slim/b
head -c "$first" "$tmp/warp.tar.xz" > .warp/slim/a/x00
tail -c +"$((first + 1))" "$tmp/warp.tar.xz" > .warp/slim/b/x01
sha256sum "$tmp/warp.tar.xz" | cut -d' ' -f1 > .warp/slim/b/sha256
ls -l .warp/slim/a .warp/slim/b
