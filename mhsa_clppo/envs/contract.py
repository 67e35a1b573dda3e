"""What the trainers, evaluation and benchmarks need from an env: the whole contract, in one place.

An env is a Brax `Env` (reset(rng) -> State, step(State, action) -> State, observation_size,
action_size) plus:

  config.episode_length   time limit in control steps (applied by Brax's EpisodeWrapper)
  final_target            the task's own success threshold (the paper's final criterion)
  failure_modes           names of the ways an episode can fail early, e.g. ("dropped",)
  physics                 the backend that steps it, resolved: "jax" (MJX), "warp" (MuJoCo Warp);
                          "mujoco" for the hand's plain-MuJoCo twin; "n/a" for an env without
                          one (the tests' toy problem). Logs, checkpoints and JSON records name
                          the backend by this word; a config that chooses one has the key
                          `physics` ("auto" | "jax" | "warp")

and these keys in every State it returns (scalars per env, float32):

  info[TARGET]            success threshold for this step; the trainer writes the curriculum's
                          current target here before each step; reset sets final_target
  metrics[SUCCESS]        1.0 on the step the episode ends successfully against info[TARGET]
  metrics[FINAL_SUCCESS]  1.0 on the step it ends successfully against final_target
  metrics[<failure mode>] 1.0 on the step it ends by that failure; logged as <mode>_rate.
                          Episodes that end otherwise are successes or time-outs
  metrics["reward/<term>"] each scaled reward term (they sum to State.reward)

Success and failures must also set State.done. Episodes that neither succeed nor fail end at the
time limit (info["truncation"], set by the EpisodeWrapper).
"""

from __future__ import annotations

from typing import Protocol, Tuple

import jax

TARGET = "target"
SUCCESS = "success"
FINAL_SUCCESS = "final_success"
REWARD_PREFIX = "reward/"


class TaskEnv(Protocol):
  """The static side of the contract (see the module docstring for the State keys)."""
  observation_size: int
  action_size: int
  final_target: float
  failure_modes: Tuple[str, ...]
  physics: str

  def reset(self, rng: jax.Array): ...

  def step(self, state, action: jax.Array): ...


def check(env) -> None:
  """Raises TypeError naming what an env lacks (shapes only: nothing is compiled or run)."""
  for attr in ("observation_size", "action_size", "final_target", "failure_modes", "physics",
               "config"):
    if not hasattr(env, attr):
      raise TypeError(f"{type(env).__name__} lacks {attr!r} (mhsa_clppo.envs.contract)")
  if "episode_length" not in env.config:
    raise TypeError(f"{type(env).__name__}.config lacks 'episode_length'")
  s0 = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
  s1 = jax.eval_shape(env.step, s0, jax.ShapeDtypeStruct((env.action_size,), "float32"))
  for s, where in ((s0, "reset"), (s1, "step")):
    missing = [k for k in (SUCCESS, FINAL_SUCCESS) + tuple(env.failure_modes) if k not in s.metrics]
    missing += [f"info[{TARGET!r}]"] if TARGET not in s.info else []
    if missing:
      raise TypeError(f"{type(env).__name__}.{where} lacks {', '.join(missing)}")
    if not any(k.startswith(REWARD_PREFIX) for k in s.metrics):
      raise TypeError(f"{type(env).__name__}.{where} reports no {REWARD_PREFIX}<term> metric")
