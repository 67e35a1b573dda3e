"""The paper's curriculum (section 1.3) as on-device state.

Phases Initial (0), Intermediate (1), Final (2). Targets, with n_epi the episodes completed in
the current phase, R = ramp_episodes (the paper's 200) and F the env's final criterion
(`env.final_target`, the paper's 0.9):
  Initial F - 0.2;  Intermediate min(F - 0.1, F - 0.2 + 0.1 n_epi / R);
  Final min(F, F - 0.1 + 0.1 n_epi / R)
which for F = 0.9 is the paper's 0.7 / min(0.8, 0.7 + 0.1 n/200) / min(0.9, 0.8 + 0.1 n/200).
The phase advances when the moving-average success rate (an exponentially weighted mean over
recent finished episodes, window ~`window` episodes) reaches `advance_threshold` and at least
`min_phase_episodes` episodes finished in the phase. The paper gives no threshold; ours is in
the trainer config (default 0.8). The moving average restarts at each phase change so that it
measures success against the new target. Episodes finishing in the same step all count.

With B parallel envs both counts are at least B (`batch_kwargs`): the first episodes to finish
after training starts are the short ones, successes, while every failure runs to the time limit,
so a rate over the first 200 finished episodes of 4,096 envs says "success" long before one
episode per env has ended (without this floor: Initial -> Final inside the first update of a
4,096-env run whose success at the 0.7 target was ~10%). At least one episode per
env in the window and in the phase makes it a rate over the whole batch. At B <= 200 (the CPU
runs) the paper-sized 200 stands unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

PHASE_NAMES = ("Initial", "Intermediate", "Final")


@struct.dataclass
class CurriculumState:
  phase: jax.Array       # [] int32
  n_epi: jax.Array       # [] float32, episodes finished in this phase
  succ_num: jax.Array    # [] float32, decayed sum of successes
  succ_den: jax.Array    # [] float32, decayed count of episodes
  target: jax.Array      # [] float32, current success threshold on delta_align


def target_for(phase: jax.Array, n_epi: jax.Array, ramp_episodes: float,
               final: float) -> jax.Array:
  ramp = 0.1 * n_epi / ramp_episodes
  return jnp.select([phase == 0, phase == 1],
                    [jnp.asarray(final - 0.2), jnp.minimum(final - 0.1, final - 0.2 + ramp)],
                    jnp.minimum(final, final - 0.1 + ramp)).astype(jnp.float32)


def init(enabled: bool, final: float) -> CurriculumState:
  """Curriculum on: start in Initial (final - 0.2). Off: Final phase at `final` (the env's
  final criterion) for good."""
  phase = jnp.asarray(0 if enabled else 2, jnp.int32)
  z = jnp.zeros((), jnp.float32)
  return CurriculumState(phase, z, z, z, jnp.asarray(final - 0.2 if enabled else final, jnp.float32))


def _rate(num: jax.Array, den: jax.Array) -> jax.Array:
  return jnp.where(den > 0, num / jnp.maximum(den, 1e-9), 0.0)


def success_rate(cs: CurriculumState) -> jax.Array:
  return _rate(cs.succ_num, cs.succ_den)


def batch_kwargs(window: float, min_phase_episodes: float, num_envs: int) -> dict:
  """{window, min_phase_episodes} for `update` with num_envs parallel envs: each at least
  num_envs (see the module docstring)."""
  return dict(window=max(float(window), float(num_envs)),
              min_phase_episodes=max(float(min_phase_episodes), float(num_envs)))


def update(cs: CurriculumState, n_done: jax.Array, n_success: jax.Array, *, enabled: bool,
           window: float, advance_threshold: float, min_phase_episodes: float,
           ramp_episodes: float, final: float) -> CurriculumState:
  """Fold in one env step's finished episodes (n_done of them, n_success successes)."""
  if not enabled:
    return cs
  decay = (1.0 - 1.0 / window) ** n_done
  num = cs.succ_num * decay + n_success
  den = cs.succ_den * decay + n_done
  n_epi = cs.n_epi + n_done
  rate = _rate(num, den)
  advance = (cs.phase < 2) & (rate >= advance_threshold) & (n_epi >= min_phase_episodes)
  phase = jnp.where(advance, cs.phase + 1, cs.phase)
  zero = jnp.zeros_like(num)
  n_epi, num, den = (jnp.where(advance, zero, x) for x in (n_epi, num, den))
  return CurriculumState(phase, n_epi, num, den, target_for(phase, n_epi, ramp_episodes, final))
