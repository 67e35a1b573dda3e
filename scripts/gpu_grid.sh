#!/usr/bin/env bash
# The whole Table 4/5 grid on one GPU in one go: the five algorithms train at once as five
# processes (their XLA compiles overlap on the host CPUs; the GPU is shared), 3 seeds each
# vmapped, the same env-step budget, then each final checkpoint is evaluated on 10,000 episodes.
# Then docs/results.md + docs/results_curves.png are regenerated from results/grid/*.json and the
# best MHSA-CL-PPO seed is exported (slim) to runs/grid/best-mhsa-cl-ppo (copy it to checkpoints/).
# Usage: bash scripts/gpu_grid.sh [TOTAL_STEPS_PER_SEED] [NUM_ENVS]; results in results/grid/.
set -u
steps=${1:-3000000}
envs=${2:-2048}
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true} XLA_PYTHON_CLIENT_MEM_FRACTION=0.15
mkdir -p results/grid runs/grid
pids=()
for algo in ddpg ppo mhsa-ppo cl-ppo mhsa-cl-ppo; do
  extra=()
  # DDPG on thousands of envs: a 1M-transition buffer and 128 gradient steps per update
  # (batch 256: each transition is sampled ~0.5 times); see mhsa_clppo/training/ddpg.py.
  [ "$algo" = ddpg ] && extra=(--set buffer_size=1048576 --set grad_steps=128)
  python3 scripts/grid.py run --algos "$algo" --seeds 3 --total-steps "$steps" --num-envs "$envs" \
      --set updates_per_call=8 "${extra[@]}" > "runs/grid/$algo.log" 2>&1 &
  pids+=($!)
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=1; done
grep -h -v warp runs/grid/*.log | grep -E "===|seed|wrote|error|Error" || true
[ $rc = 0 ] || exit $rc
python3 scripts/grid.py report || exit
python3 scripts/grid.py export --best mhsa-cl-ppo --out runs/grid/best-mhsa-cl-ppo
