#!/usr/bin/env bash
# warp-lang for the GPU machine in as few device calls as 64 MiB a call allows (two or three).
#
# ../shared/device/fetch-warp.sh leaves warp-lang's wheel in three parts (.warp/a/p1, .warp/b/p2,
# .warp/c/p3: 149 MB); with the project tree and the other wheels (.whl, ~22 MB) the 64 MiB a
# call may carry then needs four calls. A CUDA training run does not need the wheel's CPU JIT
# (bin/warp-clang.so, 69 MB: Warp loads it only if present and compiles CUDA kernels with the
# NVRTC inside bin/warp.so), its examples or its tests; what is left, as an xz tarball, is ~79 MB,
# cut into parts that each fit one call beside the tree (the first also beside the wheels):
#   .warp/slim/1/x00, .warp/slim/2/x01, ... (the last folder also holds sha256 and parts).
# Here, in the project root (~3 min on 2 cores):   bash scripts/pack_warp.sh [WHEELS]
#   (WHEELS: the wheel folder call 1 carries, default .whl; the script prints the calls.)
# Then, back to back on one warm machine (files under /tmp there survive between calls):
#   call 1: carry [WHEELS, ".warp/slim/1"]: <the usual wheel install line>; bash scripts/pack_warp.sh --stage
#   call k: carry [".warp/slim/k"]:          bash scripts/pack_warp.sh --stage
#   last:   carry [".warp/slim/N", ...]:     bash scripts/pack_warp.sh --install && export PYTHONPATH=/tmp/site
# --stage copies the carried part to /tmp/wp; --install does that too, then joins all parts,
# checks the hash and unpacks into /tmp/site, next to the wheels (it names any part not staged).
# `bash scripts/pack_warp.sh --check [WHEELS]` says whether the parts still fit beside today's
# tree (it grows with commits: at 18.3 MB it no longer left room for two parts cut when it
# was smaller); if not, rerun the script to cut them again.
# Env: PACK_WARP_LIMIT (bytes a call may carry, 67108864), PACK_WARP_MARGIN (room kept for tree
# growth and small carried folders, 1000000), WARP_STAGE (/tmp/wp), WARP_SITE (/tmp/site).
set -euo pipefail
limit=${PACK_WARP_LIMIT:-67108864}
margin=${PACK_WARP_MARGIN:-1000000}
stage=${WARP_STAGE:-/tmp/wp}
site=${WARP_SITE:-/tmp/site}
# Bytes the device tool carries of the project tree (tracked + untracked, not ignored).
tree_bytes() { git ls-files -co --exclude-standard -z | xargs -0 du -cb 2>/dev/null | tail -n 1 | cut -f1; }
same_hash() { [ "$(sha256sum "$1" | cut -d' ' -f1)" = "$(cat "$2")" ]; }
size() { find "$1" -type f -printf '%s\n' 2>/dev/null | awk '{ s += $1 } END { print s + 0 }'; }   # file bytes

if [ "${1:-}" = "--stage" ] || [ "${1:-}" = "--install" ]; then
  mkdir -p "$stage"
  shopt -s nullglob
  carried=(.warp/slim/*/x[0-9][0-9] .warp/slim/*/sha256 .warp/slim/*/parts)
  for f in "${carried[@]}"; do cp "$f" "$stage/"; done
  staged=$(cd "$stage" && ls x[0-9][0-9] 2>/dev/null | tr '\n' ' ' || true)
  echo "pack_warp: staged in $stage: ${staged:-nothing}"
  [ "$1" = "--stage" ] && exit 0
  [ -f "$stage/parts" ] && [ -f "$stage/sha256" ] || { echo "pack_warp: the last part's folder" \
      "(the one with sha256 and parts) was not carried to this machine" >&2; exit 2; }
  n=$(cat "$stage/parts"); missing=()
  for ((i = 0; i < n; i++)); do
    p=$(printf "x%02d" "$i"); [ -f "$stage/$p" ] || missing+=("$p (.warp/slim/$((i + 1)))")
  done
  [ ${#missing[@]} -eq 0 ] || { echo "pack_warp: part(s) missing in $stage: ${missing[*]}; carry" \
      "each in an earlier call to the same warm machine with --stage" >&2; exit 2; }
  for ((i = 0; i < n; i++)); do cat "$stage/$(printf "x%02d" "$i")"; done > "$stage/warp.tar.xz"
  same_hash "$stage/warp.tar.xz" "$stage/sha256" \
    || { echo "pack_warp: hash mismatch (parts of different cuts, or from another machine?)" >&2; exit 4; }
  mkdir -p "$site"
  python3 -c "import tarfile, sys; tarfile.open(sys.argv[1], 'r:xz').extractall(sys.argv[2], filter='data')" \
      "$stage/warp.tar.xz" "$site"
  echo "warp unpacked into $site"
  exit 0
fi

root=$(git rev-parse --show-toplevel); cd "$root"
if [ "${1:-}" = "--check" ]; then   # do the parts still fit beside today's tree?
  wheels=${2:-.whl}; tree=$(tree_bytes); ok=0
  [ -d .warp/slim/1 ] || { echo "pack_warp: no .warp/slim/1: run bash scripts/pack_warp.sh" >&2; exit 2; }
  for d in .warp/slim/[0-9]*; do
    k=${d##*/}; total=$((tree + $(size "$d")))
    [ "$k" = 1 ] && total=$((total + $(size "$wheels")))
    echo "call $k carries $total bytes (tree $tree + $d$([ "$k" = 1 ] && echo " + $wheels")) of $limit"
    [ "$total" -le "$limit" ] || ok=1
  done
  [ $ok -eq 0 ] || echo "too much: rerun bash scripts/pack_warp.sh $wheels (cuts the parts again)" >&2
  exit $ok
fi

wheels=${1:-.whl}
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
tree=$(tree_bytes); whl=$(size "$wheels"); total=$(size "$tmp/warp.tar.xz")
first=$((limit - tree - whl - margin)); rest=$((limit - tree - margin))
[ "$first" -gt 0 ] && [ "$rest" -gt 0 ] || { echo "pack_warp: the tree ($tree bytes) and $wheels" \
    "($whl) leave no room in $limit bytes" >&2; exit 3; }
rm -rf .warp/slim && mkdir -p .warp/slim
k=0; off=0
while [ "$off" -lt "$total" ]; do
  len=$([ "$k" -eq 0 ] && echo "$first" || echo "$rest")
  k=$((k + 1)); mkdir -p ".warp/slim/$k"
  dd if="$tmp/warp.tar.xz" of=".warp/slim/$k/$(printf "x%02d" $((k - 1)))" bs=1M \
     iflag=skip_bytes,count_bytes skip="$off" count="$len" status=none
  off=$((off + len))
done
sha256sum "$tmp/warp.tar.xz" | cut -d' ' -f1 > ".warp/slim/$k/sha256"
echo "$k" > ".warp/slim/$k/parts"
ls -l .warp/slim/*/
echo "warp-lang in $k calls, back to back on one warm machine:"
echo "  call 1: carry [\"$wheels\", \".warp/slim/1\"]: <the usual wheel install line>; bash scripts/pack_warp.sh $([ "$k" -eq 1 ] && echo --install || echo --stage)"
for ((i = 2; i <= k; i++)); do
  echo "  call $i: carry [\".warp/slim/$i\"]: bash scripts/pack_warp.sh $([ "$i" -eq "$k" ] && echo "--install && export PYTHONPATH=$site" || echo --stage)"
done
