"""A tiny problem with a known answer for the trainer tests: move the action onto a target.

obs = [target (2), zeros (2)], action (2). Reward = -|a - target|^2 + 1 on success; the episode
terminates with success once |a - target| < tolerance (and after `episode_length` steps
otherwise). The optimal policy's mean is the target itself, so a trainer that works must learn
mean ~ target. It meets mhsa_clppo.envs.contract with its own rules: success is reaching the
target (the curriculum's info["target"] is unused), and it has no way to fail early.
"""

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import Env, State

from mhsa_clppo.envs import contract

# train.py's flags for a tiny run on it (tests/conftest.py's shared run, tests/test_faults.py's
# rows): updates of 32 envs x 8 steps, one epoch each, a checkpoint after every update.
STEPS_PER_UPDATE = 32 * 8
TRAIN_FLAGS = ["--env", "ToyReach", "--num-envs", "32", "--unroll-length", "8", "--num-minibatches",
               "4", "--epochs", "1", "--updates-per-call", "1", "--checkpoint-every", "1", "--no-plot"]


def default_config():
  c = ml_collections.ConfigDict()
  c.episode_length = 8
  c.tolerance = 0.15
  return c


class ToyReach(Env):
  def __init__(self, config=None):
    self.config = config or default_config()

  observation_size = 4
  action_size = 2
  backend = "toy"
  physics = "n/a"        # no physics engine (mhsa_clppo.envs.contract)
  final_target = 0.9      # unused by its rules; the curriculum's scale only
  failure_modes = ()

  def reset(self, rng):
    rng, k = jax.random.split(rng)
    target = jax.random.uniform(k, (2,), minval=-0.5, maxval=0.5)
    obs = jnp.concatenate([target, jnp.zeros(2)])
    z = jnp.zeros(())
    info = {"rng": rng, contract.TARGET: jnp.asarray(self.final_target)}
    metrics = {contract.SUCCESS: z, contract.FINAL_SUCCESS: z, "reward/dist": z, "reward/success": z}
    return State(target, obs, z, z, metrics, info)

  def step(self, state, action):
    target = state.pipeline_state
    err = jnp.sum((jnp.clip(action, -1, 1) - target) ** 2)
    success = (jnp.sqrt(err) < self.config.tolerance).astype(jnp.float32)
    reward = -err + success
    metrics = dict(state.metrics, **{contract.SUCCESS: success, contract.FINAL_SUCCESS: success,
                                     "reward/dist": -err, "reward/success": success})
    return state.replace(reward=reward, done=success, metrics=metrics)


class ToyReachPrivileged(ToyReach):
  """ToyReach that also reports privileged state, info["privileged"] [3]: the target and the
  last step's squared error, plus `offset` (a change the policy must not notice)."""
  privileged_size = 3

  def __init__(self, config=None, offset=0.0):
    super().__init__(config)
    self.offset = offset

  def reset(self, rng):
    s = super().reset(rng)
    return s.replace(info={**s.info, "privileged": jnp.append(s.pipeline_state, 0.0) + self.offset})

  def step(self, state, action):
    s = super().step(state, action)
    err = -s.metrics["reward/dist"]
    return s.replace(info={**s.info, "privileged": jnp.append(s.pipeline_state, err) + self.offset})
