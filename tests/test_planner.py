"""The open-loop planner (mhsa_clppo/experiments/planner.py): its rollouts are the twin's physics,
its scorer counts the env's held success, a plan it reports solved succeeds in the twin, and the
feasibility CLI refuses bad input in one line."""

import json
import pathlib
import runpy

import numpy as np
import pytest

from mhsa_clppo import envs, episodes
from mhsa_clppo.envs.hand_cube_mujoco import HandCubeMujoco
from mhsa_clppo.experiments import planner
from mhsa_clppo.training import loading
from tests.test_timeouts import _about_y, _state


ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
  env = envs.load("UnderactuatedHandCubeFlip")
  sim = HandCubeMujoco(env)
  eps, _, _ = episodes.evaluation_starts(sim, 0, np.arange(2, dtype=np.int32))
  return env, sim, eps


def test_rollouts_are_the_twins_steps(bench):
  env, sim, eps = bench
  acts = np.random.default_rng(3).uniform(-1, 1, (2, 30, 12))
  qpos, qvel = planner.Planner(sim, 30).rollouts(eps[0], acts)
  assert qpos.shape == (2, 30, env.mj_model.nq) and qvel.shape == (2, 30, env.mj_model.nv)
  for p in range(2):
    e = eps[0].copy()
    for t in range(30):
      _, _, done, _ = sim.step(e, acts[p, t])
      np.testing.assert_array_equal(qpos[p, t], e.data.qpos)   # bit for bit
      np.testing.assert_array_equal(qvel[p, t], e.data.qvel)
      if done:
        break


def test_scorer_counts_the_env_held_rule(bench):
  env = bench[0]
  T, H = 20, env.hold_steps
  rest = _state(env, _about_y(-90))             # E up, at rest on the hand
  thrown = _state(env, _about_y(-90), spin=10.0)  # E up, spinning
  fallen = _state(env, _about_y(-90))
  fallen[0][env.cube_qadr + 2] -= 0.2           # 20 cm below: dropped
  qpos = np.stack([np.repeat(s[0][None], T, 0) for s in (rest, thrown, fallen)])
  qvel = np.stack([np.repeat(s[1][None], T, 0) for s in (rest, thrown, fallen)])
  score, won, failed = (np.asarray(x) for x in planner.scorer(env)(qpos, qvel))
  assert won.tolist() == [H - 1, -1, -1]        # the counter reaches hold_steps at step H - 1
  assert failed.tolist() == [False, False, True]
  assert score[0] == pytest.approx(3.0 + (T - (H - 1)) / T)
  assert score[0] > 3.0 > score[1] > score[2]


def test_a_solved_plan_succeeds_in_the_twin():
  # From the pretrained policy's own episode on the benchmark's first start (a time-out): a short
  # search repairs it.
  loaded = loading.load(ROOT / "checkpoints" / "benchmark-held262m")
  res = planner.run(loaded.env, "UnderactuatedHandCubeFlip", 1, seed=0, loaded=loaded,
                    cem=planner.CEM())
  row = res["per_episode"]["0"]
  assert row["policy_outcome"] == "timeout" and res["policy_success_rate"] == 0.0
  assert res["solved"] == 1 and row["outcome"] == "success" and res["solved_where_policy_failed"] == 1
  assert 0 < row["steps"] <= loaded.env.config.episode_length and isinstance(row["stays"], bool)
  assert res["success_rule"] == loaded.env.success_rule and res["search_from"] == "policy"
  assert any("solved by a plan" in line for line in planner.table_lines(res))


def test_policy_episode_does_not_depend_on_the_other_starts(bench):
  env, sim, eps = bench
  loaded = loading.load(ROOT / "checkpoints" / "benchmark-held262m")
  _, obs, keys = episodes.evaluation_starts(sim, 0, np.arange(2, dtype=np.int32))
  both = planner.policy_actions(loaded, sim, eps, obs, keys, 20)
  alone = planner.policy_actions(loaded, sim, eps[1:], obs[1:], keys[1:], 20)
  np.testing.assert_array_equal(both[1:], alone)


def test_hold_still_keeps_a_cube_at_rest_flipped(bench):
  env, sim, eps = bench
  qpos, qvel = _state(env, _about_y(-90))
  ep, _ = sim.start(qpos, eps[0].data.ctrl.copy())
  assert episodes.hold_still(sim, [ep], 5).tolist() == [True]


def test_feasibility_cli_resumes_only_the_same_settings(tmp_path, capsys):
  main = runpy.run_path(str(ROOT / "scripts" / "feasibility.py"))["main"]
  out = tmp_path / "f.json"
  out.write_text(json.dumps({"settings": {"checkpoint": None}, "per_episode": {}}))
  assert main(["--out", str(out)]) == 2
  assert "exists: pass --resume" in capsys.readouterr().err
  assert main(["--out", str(out), "--resume"]) == 2
  err = capsys.readouterr().err
  assert "other settings (" in err and err.count("\n") == 1


def test_chain_and_regions_of_searches(tmp_path, bench):
  env = bench[0]
  rows = lambda ok: {str(i): {"outcome": "success" if i in ok else "timeout"} for i in range(4)}
  first = {"seed": 0, "episodes": 4, "solved": 2, "per_episode": rows({0, 1}),
           "settings": {"unsolved_in": None}}
  (tmp_path / "a.json").write_text(json.dumps(first))
  second = {"seed": 0, "episodes": 2, "solved": 1, "per_episode": {"2": {"outcome": "success"},
                                                                  "3": {"outcome": "timeout"}},
            "settings": {"unsolved_in": str(tmp_path / "a.json")}}
  (tmp_path / "b.json").write_text(json.dumps(second))
  got = planner.chain(tmp_path / "b.json")
  assert [r["episodes"] for r in got] == [2, 4] and planner.unsolved(first) == [2, 3]
  lines = planner.unsolved_by_region(env, got)
  counts = [line.split(" | ")[1:3] for line in lines[2:]]
  sides = [c for line, c in zip(lines[2:], counts) if "yaw <" in line or "yaw >" in line]
  assert sum(int(n) for n, _ in sides) == 4     # every start, on one side or the other
  left = sum(int(n) * float(share.rstrip("% |")) / 100 for n, share in sides)
  assert left == pytest.approx(1.0, abs=0.01)   # start 3 alone is left unsolved (shares rounded)
