#!/usr/bin/env bash
# The whole Table 4/5 grid on one GPU in one go: the five algorithms train at once as five
# processes (their XLA compiles overlap on the host CPUs; the GPU is shared), 3 seeds each (on
# MuJoCo Warp one after another, on MJX-JAX vmapped), the same env-step budget, then each final
# checkpoint is evaluated on 10,000 episodes (MJX-JAX, deterministic) and the best MHSA-CL-PPO
# seed is exported (slim) to $RUNS/best-mhsa-cl-ppo (copy it to checkpoints/).
#
# Usage: bash scripts/gpu_grid.sh [TOTAL_STEPS_PER_SEED] [NUM_ENVS]
#   env: RESULTS (default results/grid: one <algo>.json per row), RUNS (default runs/grid),
#        ALGOS (default "ddpg ppo mhsa-ppo cl-ppo mhsa-cl-ppo"), EPISODES (default 10000),
#        SEEDS (default 3; e.g. 1 for a single DR policy for the robustness table, a third of the
#        device time: the other rows' spreads need 3),
#        LIMIT_S (default none: at this many seconds every process gets SIGTERM, saves its runs
#        and exits; run the same command again on the warm machine to resume), ENV_SETS (extra
#        --env-set KEY=VALUE words for every row, e.g. "physics=jax"), ENV_NAME (a registered env
#        for every row instead of the benchmark, e.g. UnderactuatedHandCubeFlipDR; give it its own
#        RUNS and a RESULTS outside results/grid_bench/, whose folders the report reads as
#        budgets of the benchmark task).
#   A row whose $RESULTS/<algo>.json exists for this budget is skipped, so calls add up.
#   With $OUT set (the device tool's return folder): $OUT/grid.tgz holds $RESULTS, the logs and
#   the best MHSA-CL-PPO seed's slim export.
# e.g. the benchmark grid at 10M env steps per seed:
#   RESULTS=results/grid_bench/10m RUNS=runs/grid10m LIMIT_S=520 bash scripts/gpu_grid.sh 10000000 4096
set -u
steps=${1:-3000000}
envs=${2:-2048}
results=${RESULTS:-results/grid}
runs=${RUNS:-runs/grid}
algos=${ALGOS:-ddpg ppo mhsa-ppo cl-ppo mhsa-cl-ppo}
episodes=${EPISODES:-10000}
seeds=${SEEDS:-3}
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true} XLA_PYTHON_CLIENT_MEM_FRACTION=0.15
export PYTHONUNBUFFERED=1
mkdir -p "$results" "$runs"
env_sets=()
for kv in ${ENV_SETS:-}; do env_sets+=(--env-set "$kv"); done
env_name=()
[ -n "${ENV_NAME:-}" ] && env_name=(--env "$ENV_NAME")
limit=()
[ -n "${LIMIT_S:-}" ] && limit=(timeout -k 60 "$LIMIT_S")

done_for_budget() {   # is $results/$1.json a finished row of this budget and batch, with at least
  # SEEDS seeds (and ENV_NAME's env)?
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); c=d['config']; sys.exit(not (c['total_steps'] == int(sys.argv[2]) and d['num_envs'] == int(sys.argv[3]) and d.get('num_seeds', 0) >= int(sys.argv[5]) and sys.argv[4] in ('', c.get('env_name'))))" \
      "$results/$1.json" "$steps" "$envs" "${ENV_NAME:-}" "$seeds" 2>/dev/null
}

pids=()
for algo in $algos; do
  if done_for_budget "$algo"; then echo "$algo: $results/$algo.json done, skipped"; continue; fi
  extra=()
  # DDPG on thousands of envs: a 1M-transition buffer and 128 gradient steps per update
  # (batch 256: each transition is sampled ~0.5 times at 2,048 envs, ~0.25 at 4,096); see
  # mhsa_clppo/training/ddpg.py.
  [ "$algo" = ddpg ] && extra=(--set buffer_size=1048576 --set grad_steps=128)
  resume=()
  # a saved run to continue (seed k's folder is seed<k>/, or the row's own with one seed)
  for d in "$runs/$algo"/seed0 "$runs/$algo"; do
    ls "$d"/checkpoints/[0-9]* > /dev/null 2>&1 && resume=(--resume)
  done
  "${limit[@]}" python3 scripts/grid.py run --algos "$algo" --seeds "$seeds" --total-steps "$steps" \
      --num-envs "$envs" --episodes "$episodes" --out "$runs" --results "$results" \
      --set updates_per_call=8 "${extra[@]}" "${env_name[@]}" "${env_sets[@]}" "${resume[@]}" >> "$runs/$algo.log" 2>&1 &
  pids+=($!)
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=1; done
grep -h -v warp "$runs"/*.log | grep -E "===|seed [0-9]|wrote|interrupted|rror" || true
best=()
# (only where its seeds' runs are on this machine: a call that trained other rows beside a row
# finished on an earlier machine has the JSON but not the runs)
if done_for_budget mhsa-cl-ppo && [ -d "$runs/mhsa-cl-ppo" ]; then
  python3 scripts/grid.py export --best mhsa-cl-ppo --runs "$runs" --results "$results" \
      --out "$runs/best-mhsa-cl-ppo" && best=("$runs/best-mhsa-cl-ppo")
fi
if [ -n "${OUT:-}" ]; then   # one file: the device tool returns at most 8
  tar czf "$OUT/grid.tgz" "$results" "$runs"/*.log "${best[@]}" 2>/dev/null
fi
exit $rc
