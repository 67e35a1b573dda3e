"""Data-parallel training on 2 forced host devices equals 1 device (same global batch, seed)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from mhsa_clppo import envs
    from mhsa_clppo.training import acting, ppo
    from tests.toy_env import ToyReach, default_config
    envs.register("ToyReach", ToyReach, default_config)
    assert jax.device_count() == 2, jax.devices()
    out = {}
    for n in (1, 2):
      c = ppo.default_config("mhsa-cl-ppo", "ToyReach")
      c.update(num_envs=32, unroll_length=8, num_minibatches=4, num_epochs=2,
               lr_actor=3e-3, lr_critic=3e-3, head_dim=4, hidden=32, num_devices=n)
      agent = ppo.make_agent(c, mesh=acting.make_mesh(n))
      st = ppo.init_state(agent, jax.random.PRNGKey(0))
      st, m = ppo.train_chunk(agent, st, 3)
      obs_shard = st.env_state.obs.sharding
      out[n] = dict(params=[np.asarray(x).ravel().tolist() for x in jax.tree.leaves(st.actor_params)],
                    reward=float(np.sum(m["sum/reward_sum"])),
                    n_shards=len(obs_shard.device_set))
    print(json.dumps(out))
""")


@pytest.mark.slow
def test_two_devices_match_one(tmp_path):
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
             PYTHONPATH=os.getcwd())
  res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                       cwd=os.getcwd(), timeout=600)
  assert res.returncode == 0, res.stderr[-3000:]
  out = json.loads(res.stdout.strip().splitlines()[-1])
  one, two = out["1"], out["2"]
  assert one["n_shards"] == 1 and two["n_shards"] == 2   # the env batch really is split
  assert abs(one["reward"] - two["reward"]) <= 1e-3 * max(1.0, abs(one["reward"]))
  import numpy as np
  for a, b in zip(one["params"], two["params"]):
    np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
