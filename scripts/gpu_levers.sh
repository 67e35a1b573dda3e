#!/usr/bin/env bash
# Training recipes side by side on one GPU, each as its own process (the GPU is shared), each
# `SEEDS` seeds to the same env-step budget and evaluated on `EPISODES` episodes, for lever
# studies: one recipe against another at the same budget (docs/results_held.md, "Levers").
#
# Usage: bash scripts/gpu_levers.sh TOTAL_STEPS_PER_SEED NAME="GRID.PY RUN ARGS" [NAME="..."] ...
#   e.g. bash scripts/gpu_levers.sh 62914560 plain="" asym="--set asymmetric_critic=true" \
#            dr="--env UnderactuatedHandCubeFlipDR"
#   Each recipe runs `scripts/grid.py run --algos $ALGO` with its arguments, into
#   $RUNS/<name> and $RESULTS/<name>/<algo>.json. A recipe whose JSON exists is skipped, and a
#   recipe with saved runs resumes them, so the same command can be rerun after a stop.
#   env: ALGO (default mhsa-cl-ppo), SEEDS (default 2), NUM_ENVS (4096), EPISODES (10000),
#        PHYSICS (default warp), RUNS (runs/levers), RESULTS (results/held/levers),
#        LIMIT_S (SIGTERM every process after this many seconds: each saves and exits),
#        MEM_FRACTION (each process's share of GPU memory, default 0.9 / number of recipes).
#   With $OUT set (the device tool's return folder): $OUT/levers.tgz holds $RESULTS, the logs,
#   every run's metrics and run.json, and a slim export (~1 MB) of each run's latest checkpoint
#   (not the checkpoints themselves: 100 MB of env batch at 4,096 envs). The exports run after
#   LIMIT_S, one process per run (each imports JAX): with three runs they and the tarball took
#   over 60 s on an H100, so leave ~90 s of the call's own limit past LIMIT_S.
#   RESTORE=levers.tgz (an earlier call's, carried to a fresh machine, e.g. under .dev/): each run
#   that has no checkpoint here starts from that call's export of it, and --resume trains on
#   from there (the learner is kept, the env batch starts afresh), so a machine taken back
#   between calls loses at most the call it was taken in.
set -u
[ $# -ge 2 ] || { echo "usage: bash scripts/gpu_levers.sh TOTAL_STEPS NAME=\"ARGS\" ..." >&2; exit 2; }
steps=$1; shift
algo=${ALGO:-mhsa-cl-ppo}
runs=${RUNS:-runs/levers}
results=${RESULTS:-results/held/levers}
frac=${MEM_FRACTION:-$(python3 -c "print(round(0.9 / $#, 3))")}
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true} XLA_PYTHON_CLIENT_MEM_FRACTION=$frac
export PYTHONUNBUFFERED=1
limit=()
[ -n "${LIMIT_S:-}" ] && limit=(timeout -k 60 "$LIMIT_S")
mkdir -p "$runs" "$results"
export_dir=$runs/_export   # <recipe>/<run path under the recipe>: one slim export per run
if [ -n "${RESTORE:-}" ]; then
  [ -f "$RESTORE" ] || { echo "gpu_levers: RESTORE=$RESTORE: no such file" >&2; exit 2; }
  tmp=$(mktemp -d)
  tar xzf "$RESTORE" -C "$tmp"
  old=$(find "$tmp" -type d -name _export | head -n 1)
  [ -n "$old" ] || { echo "gpu_levers: RESTORE=$RESTORE holds no exports" >&2; exit 2; }
  while IFS= read -r runjson; do   # every exported run: <old>/<recipe>/<path>/run.json
    rel=${runjson#"$old"/}; rel=${rel%/run.json}
    if [ -z "$(ls -A "$runs/$rel/checkpoints" 2>/dev/null)" ]; then
      mkdir -p "$runs/$rel" && cp -r "$(dirname "$runjson")"/. "$runs/$rel"/
      for f in metrics.jsonl curve.jsonl; do   # the curve so far (resume trims it to the export)
        [ -f "$(dirname "$old")/$rel/$f" ] && cp "$(dirname "$old")/$rel/$f" "$runs/$rel/"
      done
      echo "restored $runs/$rel from $RESTORE"
    fi
  done < <(find "$old" -name run.json)
  # Recipes finished there (their JSON) stay finished here (same RESULTS).
  [ -d "$tmp/${results#/}" ] && cp -rn "$tmp/${results#/}"/. "$results"/
  rm -rf "$tmp"
fi
pids=()
for recipe in "$@"; do
  name=${recipe%%=*}
  args=${recipe#*=}
  case $name in ''|*[!A-Za-z0-9_-]*) echo "gpu_levers: bad recipe name '$name'" >&2; exit 2;; esac
  if [ -f "$results/$name/$algo.json" ]; then echo "$name: $results/$name/$algo.json done, skipped"; continue; fi
  # shellcheck disable=SC2086  # the recipe's arguments are words
  "${limit[@]}" python3 scripts/grid.py run --algos "$algo" --seeds "${SEEDS:-2}" \
      --total-steps "$steps" --num-envs "${NUM_ENVS:-4096}" --episodes "${EPISODES:-10000}" \
      --set updates_per_call=8 --env-set physics="${PHYSICS:-warp}" --out "$runs/$name" \
      --results "$results/$name" --resume $args >> "$runs/$name.log" 2>&1 &
  pids+=($!)
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=1; done
grep -h -v warp "$runs"/*.log | grep -E "===|seed [0-9]|wrote|interrupted|rror" || true
if [ -n "${OUT:-}" ]; then   # one file: the device tool returns at most 8
  rm -rf "$export_dir"
  for recipe in "$@"; do   # each run of each recipe: its latest checkpoint, slim
    name=${recipe%%=*}
    find "$runs/$name" -mindepth 1 -type d -name checkpoints 2>/dev/null | while IFS= read -r c; do
      run=$(dirname "$c")
      python3 scripts/grid.py export --run "$run" --out "$export_dir/${run#"$runs"/}" \
          >> "$runs/$name.log" 2>&1 || echo "gpu_levers: no export of $run (see $runs/$name.log)"
    done &
  done
  wait
  tar czf "$OUT/levers.tgz" "$results" "$runs"/*.log $([ -d "$export_dir" ] && echo "$export_dir") \
      $(find "$runs" -maxdepth 4 -path "$export_dir" -prune -o \( -name metrics.jsonl -o -name run.json -o -name curve.jsonl \) -print 2>/dev/null)
fi
exit $rc
