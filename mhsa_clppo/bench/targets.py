"""The speed targets the benchmark's summary judges its rows by, keyed by what they bound.

"min": the measured value must be at least this, "max": at most. The throughput targets are for
one GPU (on a CPU the tables show them for reference); the start-up time is for a CPU.
"""

TARGETS = {
    # Our training env steps/s over env-only steps/s, same num_envs and physics.
    "train_over_env": {"min": 0.6},
    # `algo`'s training on MuJoCo Warp over Warp env-only steps/s at each num_envs (that row's
    # bar in place of train_over_env; "min_at": a higher bar at those num_envs).
    "warp_train_over_warp_env": {"min": 0.8, "algo": "mhsa-cl-ppo", "min_at": {32768: 0.85}},
    # Warp env-only steps/s over the physics ceiling (raw MuJoCo Warp, CUDA graph, no JAX) at
    # each num_envs of the same run.
    "env_over_ceiling": {"min": 0.9},
    # Our training over Brax's PPO training (its MLP), same env, batch and physics; "min_for": the
    # bar of one algo in place of "min" (MHSA-CL-PPO carries the attention actor Brax's lacks).
    "ours_over_brax": {"min": 1.5, "min_for": {"mhsa-cl-ppo": 1.3}},
    # `algo`'s training on Warp over the same on JAX (MJX) at `num_envs`: this run's, and beside
    # it (shown, not deciding) the fixed reference rate below.
    "warp_train_over_jax_train": {
        "min": 2.0, "algo": "mhsa-cl-ppo", "num_envs": 4096, "reference_sps": 255_000.0,
        "reference": ("MHSA-CL-PPO training on JAX (MJX) physics at 4,096 envs on one H200, "
                      "measured earlier, with version 0.1 (a fixed reference, not this run)")},
    # `python train.py` (default args) from launch to its first update line, seconds: with no
    # compile cache of any kind (XLA's and Warp's kernel cache empty), and with both filled.
    "startup_first_update_s": {"cold_max": 40.0, "warm_max": 10.0},
}
