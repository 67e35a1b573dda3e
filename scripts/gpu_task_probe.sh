#!/usr/bin/env bash
# Which start region can MHSA-CL-PPO learn? Trains it on several start regions of the RH56DFX
# benchmark at once, as processes sharing one GPU (paper hyperparameters, 2,048 envs each, the
# physics backend of --env-set physics, default auto = MuJoCo Warp on a CUDA GPU), for a fixed wall
# time, then evaluates each latest checkpoint on 10,000 episodes (MJX-JAX, deterministic) and
# writes results/task/probe_<run>.json + metrics_probe-<run>.jsonl (read by scripts/task_report.py).
#
# Usage: bash scripts/gpu_task_probe.sh [TRAIN_SECONDS] [RUN ...]
#   env: PHYSICS (default auto), NUM_ENVS (default 2048), EPISODES (default 10000; 0 skips
#   the evaluations, e.g. to train in several short calls and evaluate in the last), TRAIN_ARGS
#   (more train.py arguments for new runs, e.g. "--set mhsa_pallas=true"); a CPU
#   smoke test: NUM_ENVS=16 EPISODES=20 bash scripts/gpu_task_probe.sh 120 fingers-easy-s0
#   With $OUT set (the device tool's return folder) the results and a slim, backend-independent
#   copy of each run's latest checkpoint (`scripts/grid.py export`) go into one $OUT/probe.tgz.
#   runs: sideways-cl-s0 sideways-cl-s1 (the benchmark: the cube in the finger
#         grooves, |yaw| 0.8 to pi - 0.8), fingers-easy-s0 (UnderactuatedHandCubeFlipEasy);
#         default: these three. grooves-s0 grooves-s1 grooves-s2 (UnderactuatedHandCubeFlipWide,
#         the previous benchmark: |yaw| >= 0.8), grooves-cl-s0 grooves-cl-s1 (the same
#         after the curriculum's per-env episode floor), grooves-ppo-s0 grooves-ppo-s1 (PPO on it).
#   on UnderactuatedHandCubeFlipOverhang (the first RH56DFX benchmark): bench-s0 bench-s1 (two
#         seeds), overhang-s0 (x 15-17.5 mm, |y| <= 10 mm), littleside-s0 (y 0 to +15 mm),
#         easy-s0 (the Easy preset of then: x 16.5 +- 1 mm, y +- 3 mm, yaw +- 0.25), the
#         update-size levers littleside-kl02 (--set target_kl=0.02), littleside-ent01 (--set
#         entropy_coef=0.01), littleside-kl02ent01 (both), bench-kl02, bench-ent01, bench-kl02-s1,
#         and the capped bonus littleside-ent01cap, bench-ent01cap (--set max_std=1.0);
#   fingers-yawpi (the proximal finger links, y +-15 mm, any heading), fingers-yawband (the same
#         with |yaw| >= 0.8 rad): the probe from before the benchmark was limited to the grooves.
# Resumable: a run folder under runs/probe/ that holds a checkpoint is continued (--resume). At the
# deadline train.py gets SIGTERM and saves its last whole update, so calls of a few minutes each
# on a warm machine (where runs/probe/ stays) add up to one long run. A machine taken back
# mid-call takes runs/probe/ with it; the slim exports that came back in probe.tgz carry a run
# on: FROM_SLIM=<folder holding slim/<run>/ and metrics_probe-<run>.jsonl> seeds each run folder
# that has no checkpoint from its slim export (train.py --resume then keeps the learner and
# starts a fresh env batch), e.g. after `tar xzf probe.tgz -C .carry` locally and carrying .carry:
#   FROM_SLIM=.carry NUM_ENVS=4096 EPISODES=0 bash scripts/gpu_task_probe.sh 300 grooves-s0
set -u
secs=${1:-540}
shift || true
runs=("$@")
[ ${#runs[@]} -gt 0 ] || runs=(sideways-cl-s0 sideways-cl-s1 fingers-easy-s0)
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true} PYTHONUNBUFFERED=1
export XLA_PYTHON_CLIENT_PREALLOCATE=false   # several processes share the GPU
physics=${PHYSICS:-auto}
num_envs=${NUM_ENVS:-2048}
episodes=${EPISODES:-10000}
minibatches=16
[ "$num_envs" -lt 16 ] && minibatches=$num_envs
mkdir -p runs/probe results/task

args_of() {
  # The benchmark was moved onto the finger links; the runs from before that were on the
  # overhang preset of then, now UnderactuatedHandCubeFlipOverhang, so they name it (their
  # --env-set values are relative to it). --env given here wins over the loop's default.
  local oh="--env UnderactuatedHandCubeFlipOverhang" wide="--env UnderactuatedHandCubeFlipWide"
  case "$1" in
    # The previous benchmark (finger grooves, |yaw| >= 0.8), now ...Wide.
    grooves-s0) echo "--seed 0 $wide" ;;
    grooves-s1) echo "--seed 1 $wide" ;;
    grooves-s2) echo "--seed 2 $wide" ;;
    # The same runs after the curriculum's per-env episode floor (before it, runs of thousands
    # of envs skipped both phases in their first update); new names keep probe_grooves-s0.json.
    grooves-cl-s0) echo "--seed 0 $wide" ;;
    grooves-cl-s1) echo "--seed 1 $wide" ;;
    # The benchmark (the 183M run on ...Wide plateaued at 62.5%, its failures at the headings
    # near face E pointing back at the palm, so the start region changed, not the success
    # criterion): the grooves with face E pointing sideways, |yaw| 0.8 to pi - 0.8
    # (init.cube_yaw_gap 0.8 about yaw pi).
    sideways-cl-s0) echo "--seed 0" ;;
    sideways-cl-s1) echo "--seed 1" ;;
    grooves-ppo-s0) echo "--seed 0 --algo ppo $wide" ;;   # PPO on ...Wide (paper's Tables 4-5)
    grooves-ppo-s1) echo "--seed 1 --algo ppo $wide" ;;
    fingers-easy-s0) echo "--seed 0 --env UnderactuatedHandCubeFlipEasy" ;;
    bench-s0) echo "--seed 0 $oh" ;;
    bench-s1) echo "--seed 1 $oh" ;;
    overhang-s0) echo "--seed 0 $oh --env-set init.cube_pos=0.01625,0.0,0.01 --env-set init.cube_xy_noise=0.00125,0.010" ;;
    littleside-s0) echo "--seed 0 $oh --env-set init.cube_pos=0.015,0.0075,0.01 --env-set init.cube_xy_noise=0.0025,0.0075" ;;
    easy-s0) echo "--seed 0 $oh --env-set init.cube_pos=0.0165,0.0,0.01 --env-set init.cube_xy_noise=0.001,0.003 --env-set init.cube_yaw_noise=0.25" ;;
    # The update-size levers (an earlier probe: at the paper's settings the policy's entropy
    # fell 10.8 -> 3.8 and approx. KL rose to 0.2-0.8 by 40M steps): KL early stop, entropy bonus.
    littleside-kl02) echo "$(args_of littleside-s0) --set target_kl=0.02" ;;
    littleside-ent01) echo "$(args_of littleside-s0) --set entropy_coef=0.01" ;;
    littleside-kl02ent01) echo "$(args_of littleside-s0) --set target_kl=0.02 --set entropy_coef=0.01" ;;
    bench-kl02) echo "$(args_of bench-s0) --set target_kl=0.02" ;;
    bench-ent01) echo "$(args_of bench-s0) --set entropy_coef=0.01" ;;
    bench-kl02-s1) echo "$(args_of bench-s1) --set target_kl=0.02" ;;
    littleside-ent01cap) echo "$(args_of littleside-ent01) --set max_std=1.0" ;;
    bench-ent01cap) echo "$(args_of bench-ent01) --set max_std=1.0" ;;
    # The cube on the proximal finger links (centre x 36-50 mm, beyond the knuckle axes), y
    # uniform +-15 mm, any heading: near yaw 0 curling tips it E-up (measured: a constant curl
    # and random actions flip 98-100% at yaw +-0.5); sideways it must be rolled by the fingers.
    fingers-yawpi) echo "--seed 0 $oh --env-set init.cube_pos=0.043,0.0,0.0033 --env-set init.cube_xy_noise=0.007,0.015 --env-set init.cube_yaw_noise=3.14159" ;;
    # The same without the headings a curl solves (|yaw| >= 0.8 rad: yaw 0.8 to 2 pi - 0.8).
    fingers-yawband) echo "$(args_of fingers-yawpi) --env-set init.cube_yaw=3.14159 --env-set init.cube_yaw_noise=2.34159" ;;
    *) echo "unknown run $1 (grooves-s0 grooves-s1 grooves-s2 grooves-cl-s0 grooves-cl-s1 sideways-cl-s0 sideways-cl-s1 grooves-ppo-s0 grooves-ppo-s1 fingers-easy-s0 bench-s0 bench-s1 overhang-s0" \
            "littleside-s0 easy-s0 littleside-kl02 littleside-ent01 littleside-kl02ent01 bench-kl02" \
            "bench-ent01 bench-kl02-s1 littleside-ent01cap bench-ent01cap fingers-yawpi fingers-yawband)" >&2; return 2 ;;
  esac
}

for r in "${runs[@]}"; do args_of "$r" > /dev/null || exit 2; done
if [ -n "${FROM_SLIM:-}" ]; then
  for r in "${runs[@]}"; do
    slim=$FROM_SLIM/runs/probe/slim/$r
    [ -d "$slim" ] || slim=$FROM_SLIM/slim/$r
    if ! ls runs/probe/"$r"/checkpoints/[0-9]* > /dev/null 2>&1 && [ -d "$slim" ]; then
      rm -rf "runs/probe/$r" && cp -r "$slim" "runs/probe/$r" || exit 3
      m=$FROM_SLIM/results/task/metrics_probe-$r.jsonl
      [ -f "$m" ] || m=$FROM_SLIM/metrics_probe-$r.jsonl
      [ -f "$m" ] && cp "$m" "runs/probe/$r/metrics.jsonl"
      echo "$r: continues from the slim export $slim"
    fi
  done
fi
pids=()
for r in "${runs[@]}"; do
  out=runs/probe/$r
  if ls "$out"/checkpoints/[0-9]* > /dev/null 2>&1; then
    cmd=(python3 train.py --resume --out "$out" --no-plot)
    # PHYSICS named: continue on that backend (a slim export starts a fresh env batch anyway).
    [ -n "${PHYSICS:-}" ] && cmd+=(--env-set physics="$PHYSICS")
  else
    # shellcheck disable=SC2046
    cmd=(python3 train.py --algo mhsa-cl-ppo --num-envs "$num_envs" --num-minibatches "$minibatches"
         --total-steps 200000000 --updates-per-call 5
         --checkpoint-every 20 --no-plot --env-set physics="$physics" --out "$out"
         --env UnderactuatedHandCubeFlip $(args_of "$r") ${TRAIN_ARGS:-})   # named: on a CPU train.py's default differs
  fi
  # SIGTERM at the deadline: train.py saves the last whole update and exits (-k: kill if stuck).
  ( timeout -k 60 "$secs" "${cmd[@]}" > "runs/probe/$r.log" 2>&1 ) &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
for r in "${runs[@]}"; do
  grep -v "^W0\|^I0" "runs/probe/$r.log" | tail -n 1
  cp "runs/probe/$r/metrics.jsonl" "results/task/metrics_probe-$r.jsonl" 2>/dev/null
done
for r in "${runs[@]}"; do
  python3 scripts/grid.py export --run "runs/probe/$r" --out "runs/probe/slim/$r" 2>&1 | tail -n 1
done
if [ -n "${OUT:-}" ]; then   # one file: the device tool returns at most 8
  tar czf "$OUT/probe.tgz" results/task/metrics_probe-*.jsonl runs/probe/*.log runs/probe/slim
fi
[ "$episodes" -gt 0 ] || exit 0
# One evaluation at a time, each with its own time limit (EVAL_S, default 150 s: ~50 s on an H100
# for 10,000 episodes): five at once after training printed nothing within ~150 s on the H100
# and were cut off by the call limit. Slim checkpoints: the physics batch is not read.
for r in "${runs[@]}"; do
  timeout -k 10 "${EVAL_S:-150}" python3 -m mhsa_clppo.evaluate --checkpoint "runs/probe/slim/$r" \
      --episodes "$episodes" --json 2> "runs/probe/$r.eval.log" | tail -n 1 > "runs/probe/$r.eval.json"
  if python3 -c "import json,sys; json.load(open(sys.argv[1]))" "runs/probe/$r.eval.json" 2>/dev/null; then
    mv "runs/probe/$r.eval.json" "results/task/probe_$r.json"
  else
    echo "$r: evaluation failed or timed out (runs/probe/$r.eval.log)"
  fi
done
for r in "${runs[@]}"; do
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(sys.argv[2], d['env_steps_trained'], 'steps:', d['success_rate'], d['success_ci95'])" \
      "results/task/probe_$r.json" "$r" 2>/dev/null || echo "$r: no evaluation"
done
[ -n "${OUT:-}" ] && tar czf "$OUT/probe.tgz" results/task/metrics_probe-*.jsonl results/task/probe_*.json \
    runs/probe/*.log runs/probe/slim 2>/dev/null
exit 0
