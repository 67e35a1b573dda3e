"""The grid (mhsa_clppo.experiments: grid.py runs it, report.py regenerates docs/results.md from
the results JSON alone, no typed numbers), the task report and the slim export."""

import json
import pathlib
import re

import pytest

from mhsa_clppo.experiments import grid, report, task_report
from mhsa_clppo.training import manifest, slim

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _record(algo, successes, avg_steps):
  seeds = []
  for k, (s, a) in enumerate(zip(successes, avg_steps)):
    curve = [{"env_steps": 1000 * (i + 1), "episode_reward": 10.0 * i + k,
              "success_rate": 0.1 * i, "final_success_rate": 0.1 * i} for i in range(4)]
    seeds.append({"seed": k, "curve": curve, "final_train": {},
                  "eval": {"success_rate": s, "avg_steps": a, "min_steps": int(a) - 3,
                           "drop_rate": 0.0, "timeout_rate": 1.0 - s}})
  return {"algo": algo, "seeds": seeds, "env_steps": 4000, "num_envs": 8,
          "num_seeds": len(seeds), "train_wall_s": 12.0, "train_steps_per_second": 1000.0,
          "device": "cpu", "physics": "jax", "episodes": 100}


def test_report_tables_come_from_the_json(tmp_path):
  res = tmp_path / "results"
  res.mkdir()
  (res / "ppo.json").write_text(json.dumps(_record("ppo", [0.99, 0.98], [14.0, 16.0])))
  (res / "mhsa-cl-ppo.json").write_text(json.dumps(_record("mhsa-cl-ppo", [0.5, 0.7], [30.0, 20.0])))
  (res / "NOTES.md").write_text("## analysis here\n")
  doc = tmp_path / "r.md"
  assert report.write(ROOT, results=[str(res)], doc=str(doc)) == (doc, tmp_path / "r_curves.png")
  md = doc.read_text()
  assert "| PPO (Baseline) | 98.50 ± 0.50 | 99.00, 98.00 | 0.00 ± 0.00 | 1.50 ± 0.50 | 40.57 |" in md
  assert "| MHSA-CL-PPO (Proposed) | 60.00 ± 10.00 | 50.00, 70.00 | 0.00 ± 0.00 | 40.00 ± 10.00 | 82.31 |" in md
  assert "| MHSA-CL-PPO (Proposed) | 25.0 ± 5.0 | 17 | 40.8 | 20 |" in md
  assert "DDPG" not in md.split("## Training budget")[0]       # rows only for algos that ran
  assert "| PPO (Baseline) < MHSA-CL-PPO (Proposed) | -38.50 | separated, in the opposite order |" in md
  assert "| PPO (Baseline) < CL-PPO |" not in md                  # CL-PPO did not run
  # With intervals: per-seed CIs in Table 4 and the ordering verdicts.
  cl = _record("cl-ppo", [0.40, 0.42], [30.0, 20.0])
  ppo = _record("ppo", [0.20, 0.41], [30.0, 20.0])
  for rec, cis in ((cl, ([0.39, 0.41], [0.41, 0.43])), (ppo, ([0.19, 0.21], [0.40, 0.42]))):
    for seed, ci in zip(rec["seeds"], cis):
      seed["eval"]["success_ci95"] = ci
  (res / "cl-ppo.json").write_text(json.dumps(cl))
  (res / "ppo.json").write_text(json.dumps(ppo))
  report.write(ROOT, results=[str(res)], doc=str(doc))
  md = doc.read_text()
  assert "| CL-PPO | 41.00 ± 1.00 | 40.00 (39.00-41.00), 42.00 (41.00-43.00) | 0.00 ± 0.00 | 59.00 ± 1.00 | 45.01 |" in md
  assert "| PPO (Baseline) < CL-PPO | +10.50 | not separated (intervals overlap) |" in md
  # MHSA-CL-PPO's record has no intervals: its point estimates (50, 70) stand in for them.
  assert "| CL-PPO < MHSA-CL-PPO (Proposed) | +19.00 | separated, as the paper orders them |" in md
  ppo["seeds"][1]["eval"].update(success_rate=0.30, success_ci95=[0.29, 0.31])
  (res / "ppo.json").write_text(json.dumps(ppo))
  report.write(ROOT, results=[str(res)], doc=str(doc))
  assert "| PPO (Baseline) < CL-PPO | +16.00 | separated, as the paper orders them |" in doc.read_text()
  assert f"--doc {doc}" in md and "## analysis here" in md
  assert (tmp_path / "r_curves.png").stat().st_size > 1000


def test_report_puts_budgets_side_by_side(tmp_path):
  small, big = tmp_path / "10m", tmp_path / "20m"
  for folder, steps, rows in ((small, 4000, ("ppo", "cl-ppo")), (big, 8000, ("ppo", "ddpg", "mhsa-ppo"))):
    folder.mkdir()
    for algo in rows:
      rec = _record(algo, [0.2, 0.4] if steps == 4000 else [0.6, 0.8], [20.0, 30.0])
      # At 8,000 (2 seeds): ppo resumed at 4,000 (vmapped); ddpg resumed at its end, i.e. the
      # writing process only evaluated; mhsa-ppo on Warp (seeds one by one): seed 0's run was
      # done (resumed_at is seed 0's), seed 1 had 2,000 steps left.
      resumed, trained = {"ppo": (4000, 8000), "ddpg": (8000, 0), "mhsa-ppo": (8000, 2000)}.get(
          algo, (0, 2 * steps)) if steps == 8000 else (0, 2 * steps)
      rec.update(env_steps=steps, resumed_at_env_steps=resumed, train_steps_per_second=trained / 12.0)
      if algo == "mhsa-ppo":
        rec["physics"] = "warp"
      (folder / f"{algo}.json").write_text(json.dumps(rec))
  doc = tmp_path / "r.md"
  # Given largest first: the report still goes smallest budget first.
  report.write(ROOT, results=[str(big), str(small)], doc=str(doc), appendix="")
  md = doc.read_text()
  assert "| Algorithm | 0.0M env steps | 0.0M env steps | paper |" in md
  assert "| PPO (Baseline) | 30.00 ± 10.00 | 70.00 ± 10.00 | 40.57 |" in md
  assert "| CL-PPO | 30.00 ± 10.00 | not run | 45.01 |" in md
  assert md.index("4,000 |") < md.index("8,000 |")
  assert "(resumed: the last process trained 8,000 of the 16,000 env steps; wall time and rate are its part's) | 667 | MJX-JAX |" in md
  assert "(trained by an earlier, stopped process; this figure is evaluation only) | n/a | MJX-JAX |" in md
  assert "(resumed: the last process trained 2,000 of the 16,000 env steps; wall time and rate are its part's) | 167 | MuJoCo Warp |" in md
  assert "Training physics by budget: 0.0M: MJX-JAX; 0.0M: MJX-JAX, MuJoCo Warp." in md
  assert "Appendix" not in md
  with pytest.raises(ValueError, match=f"no results in {tmp_path / 'none'}"):
    report.write(ROOT, results=[str(small), str(tmp_path / "none")], doc=str(doc))


def test_report_and_export_fail_clearly_without_results(tmp_path):
  with pytest.raises(ValueError, match="no results in"):
    report.write(ROOT, results=[str(tmp_path)], doc=str(tmp_path / "r.md"))
  with pytest.raises(ValueError, match="no mhsa-cl-ppo.json"):
    grid.export(str(tmp_path / "x"), ROOT, best="mhsa-cl-ppo", runs="runs/grid", results=str(tmp_path))
  assert not (tmp_path / "r.md").exists() and not (tmp_path / "x").exists()


def test_task_report_comes_from_the_result_files(tmp_path):
  import json as _json  # pylint: disable=import-outside-toplevel
  res = tmp_path / "task"
  res.mkdir()
  b = {"env": "E", "physics": "jax", "device": "D", "searched": 10, "structured": 6, "search_starts": 4,
       "baselines": [{"name": "best constant action", "success_rate": 0.0123, "ci95": [0.01, 0.02],
                      "starts": 1000}]}
  (res / "baselines_hard.json").write_text(_json.dumps(b))
  e = {"algo": "ppo", "env_steps_trained": 1234, "episodes": 1000, "success_rate": 0.5, "success_ci95": [0.4, 0.6],
       "drop_rate": 0.1, "timeout_rate": 0.4, "avg_steps": 40.0, "min_steps": 20, "device": "D"}
  (res / "eval_ppo.json").write_text(_json.dumps(e))
  start = {"cube_pos": [0.01625, 0.0, 0.01], "cube_xy_noise": [0.00125, 0.01], "cube_yaw_noise": 0.5}
  (res / "probe_overhang-s0.json").write_text(_json.dumps(dict(e, algo="mhsa-cl-ppo", start=start)))
  smap = {"env": "E", "algo": "ppo", "env_steps_trained": 99, "x_mm": [13.0, 16.0, 16.5],
          "y_mm": [-10.0, 0.0, 10.0], "yaw": [-0.1, 0.1, 0.2], "outcome": [0, 1, 1]}
  (res / "start_map.json").write_text(_json.dumps(smap))
  rows = [{"env_steps": 10 * k, "final_success_rate": 0.1 * k, "success_rate": 0.1 * k,
           "episode_reward": k, "align_target": 0.9, "wall_s": k, "steps_per_second": 100.0}
          for k in range(1, 4)]
  (res / "metrics_ppo.jsonl").write_text("\n".join(_json.dumps(r) for r in rows))
  doc, png = tmp_path / "t.md", tmp_path / "t.png"
  assert task_report.write(res, doc, png, ROOT)
  text = doc.read_text()
  assert "| E | best constant action | 1.2% | 1.0-2.0% | 1,000 | D (jax) |" in text
  assert "| eval_ppo | ppo | n/a | 1,234 | 1,000 | 50.00% | 40.00-60.00% |" in text and png.stat().st_size > 1000
  assert ("| probe_overhang-s0 | mhsa-cl-ppo | x 15-17.5 mm, y -10..+10 mm, yaw +-0.5 | 1,234 | 1,000 | 50.00% |"
          in text)
  assert task_report.smooth([0.0, 1.0, 2.0, 3.0], k=2) == [0.0, 0.5, 1.5, 2.5]
  rows = [{"env_steps": 6e6 + k, "final_success_rate": 0.001 * k, "success_rate": 0.01 * k, "entropy": 2.0,
           "approx_kl": 0.01, "episode_reward": 1.0, "align_target": 0.7, "wall_s": 1.0,
           "steps_per_second": 1.0} for k in (1, 3)]
  (res / "metrics_probe-x.jsonl").write_text("\n".join(_json.dumps(r) for r in rows))
  task_report.write(res, doc, png, ROOT)
  assert "| probe-x | 5-10 | 2 | 2.00% | 0.200% | 2.00 | 0.0100 | 8.0 |" in doc.read_text()
  # An update-size lever run gets the lever figure beside its run at the paper's settings.
  (res / "metrics_probe-x-s0.jsonl").write_text("\n".join(_json.dumps(r) for r in rows))
  (res / "metrics_probe-x-kl02.jsonl").write_text("\n".join(_json.dumps(dict(r, epochs=2.0)) for r in rows))
  task_report.write(res, doc, png, ROOT)
  assert "| probe-x-kl02 | 5-10 | 2 | 2.00% | 0.200% | 2.00 | 0.0100 | 2.0 |" in doc.read_text()
  assert "task_probe_levers.png" in doc.read_text() and (tmp_path / "task_probe_levers.png").stat().st_size > 1000
  assert "| x in [15, 17.5) mm | 2 | 2 | 100.0% |" in text and "| y in [-15, -5) mm | 1 | 0 | 0.0% |" in text
  with pytest.raises(ValueError, match="no results folder"):
    task_report.write(tmp_path / "nope", doc, png, ROOT)


def test_export_reads_a_run_whose_env_batch_another_backend_saved(tmp_path, toy_run):
  """A MuJoCo Warp run saves its env batch in Warp's Data layout (e.g. a sparse mass matrix
  M [B, 28] where MJX-JAX has [B, 18, 18]); export must read the learner and leave that alone."""
  import shutil  # pylint: disable=import-outside-toplevel
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import checkpoint, loading, ppo  # pylint: disable=import-outside-toplevel

  d = tmp_path / "run"
  shutil.copytree(toy_run, d)
  cfg = loading.config_from_settings(manifest.read(d)[0])
  state = checkpoint.restore(checkpoint.find_step_dir(d),
                             ppo.init_state(ppo.make_agent(cfg), jax.random.PRNGKey(0)))
  foreign = state.replace(env_state={"pipeline_state": {"_impl": {"M": jnp.ones((cfg.num_envs, 28))}}})
  mgr = checkpoint.manager(d)
  checkpoint.save(mgr, 7, foreign)
  mgr.close()
  settings, prov = manifest.read(d)
  manifest.write(d, settings, dict(prov, physics="warp"))
  with pytest.raises(checkpoint.CheckpointError, match="env_state"):
    checkpoint.restore(d / "checkpoints" / "7", state)       # the whole state cannot be read back
  assert slim.write(d, tmp_path / "slim", ROOT) == d / "checkpoints" / "7"
  exported = loading.load(tmp_path / "slim")
  assert exported.step == 7 and exported.config.num_envs == 1
  _, prov = manifest.read(tmp_path / "slim")
  assert prov["physics"] == "warp" and prov["num_envs"] == cfg.num_envs
  assert prov["env_steps_trained"] == int(state.update) * cfg.num_envs * cfg.unroll_length
  for x, y in zip(jax.tree.leaves(exported.params.actor_params), jax.tree.leaves(state.actor_params)):
    np.testing.assert_array_equal(x, y)
  # Exporting again into the same folder replaces the earlier export (gpu_grid.sh reruns do);
  # a folder that holds anything else is refused.
  slim.write(d, tmp_path / "slim", ROOT)
  assert [p.name for p in (tmp_path / "slim" / "checkpoints").iterdir()] == ["7"]
  with pytest.raises(ValueError, match="holds no earlier export"):
    slim.write(d, d, ROOT)
  assert (d / "checkpoints" / "7").exists()
  with pytest.raises(ValueError, match="holds the run to export"):
    slim.write(tmp_path / "slim", tmp_path / "slim", ROOT)
  assert (tmp_path / "slim" / "checkpoints" / "7").exists()


@pytest.mark.slow
def test_grid_run_trains_warp_seeds_one_by_one_and_resumes(tmp_path, monkeypatch):
  monkeypatch.setattr(grid, "physics_of", lambda cfg: "warp")   # as on a GPU with warp-lang
  runs, res = tmp_path / "runs", tmp_path / "res"
  tiny = dict(seeds=2, seed=0, num_envs=8, episodes=4, out=str(runs), results=str(res),
              sets=["unroll_length=8", "num_minibatches=2", "num_epochs=1", "hidden=32",
                    "updates_per_call=1", "checkpoint_every=1"], log=lambda _: None)
  assert grid.run(["ppo"], total_steps=64, **tiny)
  rec = json.loads((res / "ppo.json").read_text())
  assert [s["seed"] for s in rec["seeds"]] == [0, 1] and rec["num_seeds"] == 2
  for k in (0, 1):   # the vmapped group's folders, each a single-seed run with its own seed
    d = runs / "ppo" / f"seed{k}"
    assert manifest.read(d)[0]["seed"] == k
    assert (d / "checkpoints" / "1").is_dir()
  assert grid.run(["ppo"], total_steps=128, resume=True, **tiny)
  for k in (0, 1):
    rows = [json.loads(l) for l in (runs / "ppo" / f"seed{k}" / "metrics.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows] == [1, 2]
  # Warm-started rows: each seed's run names its source; a resume keeps it (no second warm start).
  src = str(runs / "ppo" / "seed0")
  warm = dict(tiny, out=str(tmp_path / "warm"), results=str(tmp_path / "warm_res"))
  assert grid.run(["ppo"], total_steps=64, init_from=src, **warm)
  assert json.loads((tmp_path / "warm_res" / "ppo.json").read_text())["init_from"] == src
  assert grid.run(["ppo"], total_steps=128, init_from=src, resume=True, **warm)
  for k in (0, 1):
    d = tmp_path / "warm" / "ppo" / f"seed{k}"
    assert manifest.read(d)[1]["init_from"]["env_steps_trained"] == 128   # the source's 2 updates
    rows = [json.loads(l) for l in (d / "metrics.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows] == [1, 2]


def test_report_robustness_table_from_json(tmp_path):
  row = lambda name, p: {"name": name, "mjx": {"success_rate": p, "success_ci95": [p - 0.03, p + 0.03]}}
  for stem, p in (("benchmark-a", 0.4), ("benchmark-b", 0.6)):
    (tmp_path / f"{stem}.json").write_text(json.dumps(
        {"env": "UnderactuatedHandCubeFlip", "env_steps_trained": 4_000_000, "episodes": 1000,
         "rows": [row("nominal", p), row("friction x0.5", p / 2)]}))
  lines = report.robustness_lines(sorted(tmp_path.glob("benchmark-*.json")))
  table = [l for l in lines if l.startswith("| ")]
  assert "benchmark-a (4.0M steps): MJX" in table[0] and "benchmark-b" in table[0]
  assert table[1] == "| nominal | 40.0 (37.0-43.0) | n/a | 60.0 (57.0-63.0) | n/a |"
  assert table[2].startswith("| friction x0.5 | 20.0 (17.0-23.0)")
  assert "pinned" not in "".join(lines)
  # A DR policy's column: both envs named, and why they are the same task here.
  (tmp_path / "benchmark-c.json").write_text(json.dumps(
      {"env": "UnderactuatedHandCubeFlipDR", "env_steps_trained": 4_000_000, "episodes": 1000,
       "rows": [row("nominal", 0.5)]}))
  text = "".join(report.robustness_lines(sorted(tmp_path.glob("benchmark-*.json"))))
  assert "`UnderactuatedHandCubeFlip` / `UnderactuatedHandCubeFlipDR`" in text and "pinned" in text
  assert "--env-set" not in text
  # A policy met on another env than its own: the heading names the overrides.
  (tmp_path / "benchmark-d.json").write_text(json.dumps(
      {"env": "UnderactuatedHandCubeFlip", "env_steps_trained": 4_000_000, "episodes": 1000,
       "env_set": ["init.cube_yaw_gap=0.8"], "rows": [row("nominal", 0.8)]}))
  text = "".join(report.robustness_lines(sorted(tmp_path.glob("benchmark-*.json"))))
  assert "benchmark-d (4.0M steps; --env-set init.cube_yaw_gap=0.8): MJX" in text
  assert "unless its heading names --env-set overrides" in text
  # A warm-started DR policy (train.py --init-from): both stages of its training.
  (tmp_path / "benchmark-e.json").write_text(json.dumps(
      {"env": "UnderactuatedHandCubeFlipDR", "env_steps_trained": 3_000_000, "episodes": 1000,
       "init_from": {"checkpoint": "checkpoints/x/checkpoints/9", "env_steps_trained": 182_845_440,
                     "env_name": "UnderactuatedHandCubeFlip"}, "rows": [row("nominal", 0.7)]}))
  text = "".join(report.robustness_lines(sorted(tmp_path.glob("benchmark-*.json"))))
  assert "benchmark-e (182.8M steps on Flip, then 3.0M steps on FlipDR): MJX" in text
  # A warm start of a warm start: every stage, first to last.
  (tmp_path / "benchmark-f.json").write_text(json.dumps(
      {"env": "UnderactuatedHandCubeFlipDR", "env_steps_trained": 3_014_656, "episodes": 1000,
       "init_from": {"checkpoint": "c/7", "env_steps_trained": 3_014_656,
                     "env_name": "UnderactuatedHandCubeFlipDR",
                     "init_from": {"checkpoint": "c/9", "env_steps_trained": 182_845_440,
                                   "env_name": "UnderactuatedHandCubeFlip"}},
       "rows": [row("nominal", 0.7)]}))
  text = "".join(report.robustness_lines(sorted(tmp_path.glob("benchmark-*.json"))))
  assert ("benchmark-f (182.8M steps on Flip, then 3.0M steps on FlipDR, then 3.0M steps on "
          "FlipDR): MJX") in text
  (tmp_path / "benchmark-f.json").unlink()
  assert "rerun" not in text
  # Cells rerun with robustness.py --update are listed under the table.
  d = json.loads((tmp_path / "benchmark-a.json").read_text())
  d["updates"] = [{"rows": ["friction x0.5"], "backends": ["mujoco"], "wall_s": 9.0}]
  (tmp_path / "benchmark-a.json").write_text(json.dumps(d))
  text = "".join(report.robustness_lines(sorted(tmp_path.glob("benchmark-*.json"))))
  assert "(`scripts/robustness.py --update`): benchmark-a: friction x0.5 (mujoco)." in text
  # Several reruns of one file: one entry, a cell's engines merged, rows grouped by engines.
  d["updates"] += [{"rows": ["nominal", "friction x0.5"], "backends": ["mjx"], "wall_s": 9.0},
                   {"rows": ["latency +1 step"], "backends": ["mujoco"], "wall_s": 9.0}]
  (tmp_path / "benchmark-a.json").write_text(json.dumps(d))
  text = "".join(report.robustness_lines(sorted(tmp_path.glob("benchmark-*.json"))))
  assert ("benchmark-a: friction x0.5 (mujoco, mjx), nominal (mjx), latency +1 step (mujoco)."
          in text), text
  assert report.robustness_lines([]) == []


def test_transfer_table_from_json(tmp_path):
  ev = lambda p, env, det: {"success_rate": p, "success_ci95": [p - 0.01, p + 0.01], "drop_rate": 0.02,
                            "timeout_rate": 1 - p - 0.02, "avg_steps": 30.0, "episodes": 10000,
                            "seed": 0, "device": "gpu (X)", "env": env, "deterministic_gpu_ops": det}
  assert report.transfer_lines(tmp_path, ROOT) == []              # no <budget>/transfer.json: no table
  b = tmp_path / "50m"
  b.mkdir()
  rec = _record("mhsa-cl-ppo", [0.79], [28.0])
  rec["seeds"][0]["eval"] = ev(0.79, "UnderactuatedHandCubeFlipDR", False)
  (b / "mhsa-cl-ppo.json").write_text(json.dumps(rec))
  (b / "transfer.json").write_text(json.dumps({"about": "How it ran.", "evals": [
      {"policy": "checkpoints/dr", "trained_on": "UnderactuatedHandCubeFlipDR", "training_seed": 0,
       "record": "mhsa-cl-ppo.json", "evaluated_on": "UnderactuatedHandCubeFlipDR", "env_set": [],
       "command": "bash scripts/gpu_grid.sh"},
      {"policy": "checkpoints/nominal", "trained_on": "UnderactuatedHandCubeFlip", "training_seed": 1,
       "evaluated_on": "UnderactuatedHandCubeFlipDR", "env_set": ["randomize.enabled=True", "a=1"],
       "command": "python -m mhsa_clppo.evaluate", "eval": ev(0.75, "UnderactuatedHandCubeFlip", True),
       "training": {"wall_s": 100.0, "env_steps_per_second": 2000, "command": "python train.py"}}]}))
  lines = report.transfer_lines(tmp_path, ROOT)
  table = [l for l in lines if l.startswith("| ")]
  # The record's single seed, with its training; the other row as the checkpoint's env + overrides.
  assert table[1] == ("| `checkpoints/dr` | `...FlipDR` (0) | `...FlipDR` | 79.00 (78.00-80.00) | 2.00 | "
                      "19.00 | 30.0 | 10,000 (0) | gpu (X), deterministic ops no |")
  assert table[2].startswith("| `checkpoints/nominal` | `...Flip` (1) | `...FlipDR` (as `...Flip` + 2 "
                             "--env-set) | 75.00 (74.00-76.00) |") and table[2].endswith("ops yes |")
  text = "\n".join(lines)
  assert "How it ran." in text and "`bash scripts/gpu_grid.sh`; `python -m mhsa_clppo.evaluate`" in text
  assert ("Training: seed 0 0.0M env steps in 12 s, 1,000 env steps/s (MJX-JAX, cpu); seed 1 in "
          "100 s, 2,000 env steps/s (`python train.py`).") in text
  rec["num_seeds"] = 2        # a row names one seed of a record
  (b / "mhsa-cl-ppo.json").write_text(json.dumps(rec))
  with pytest.raises(ValueError, match="has 2 seeds"):
    report.transfer_lines(tmp_path, ROOT)


def test_seed_spread_table_from_seed_groups(tmp_path):
  def rec(nominal, edge, **kw):
    rows = [{"name": "nominal", "mjx": {"success_rate": nominal}, "mujoco": {"success_rate": nominal - 0.02}},
            {"name": "cube edge 2.2 cm", "mjx": {"success_rate": edge}}]
    return {"algo": "mhsa-cl-ppo", "env": "E", "env_set": [], "env_steps_trained": 3_000_000,
            "episodes": 1000, "seed": 0, "init_from": {"checkpoint": "c/9"}, "rows": rows, **kw}
  (tmp_path / "a.json").write_text(json.dumps(rec(0.80, 0.70)))
  (tmp_path / "b.json").write_text(json.dumps(rec(0.76, 0.64, env_set=None)))
  (tmp_path / "c.json").write_text(json.dumps({**rec(0.5, 0.5), "rows": rec(0.5, 0.5)["rows"][:1]}))
  assert report.seed_spread_lines(tmp_path) == []          # no seed_groups.json: no table
  (tmp_path / "seed_groups.json").write_text(json.dumps({"recipe R": {"s0": "a.json", "s1": "b.json"}}))
  lines = report.seed_spread_lines(tmp_path)
  table = [l for l in lines if l.startswith("| ")]
  assert table[0].startswith("| perturbation | MJX s0 | MJX s1 | MuJoCo s0 | MuJoCo s1 | MJX mean")
  assert table[1] == "| nominal | 80.0 | 76.0 | 78.0 | 74.0 | 78.0 ± 2.0 | 4.0 | 76.0 ± 2.0 | 4.0 |"
  assert table[2] == "| cube edge 2.2 cm | 70.0 | 64.0 | n/a | n/a | 67.0 ± 3.0 | 6.0 | n/a | n/a |"
  # Each seed's mean over the rows every seed has in that engine (MJX both rows, MuJoCo one).
  assert table[3] == ("| mean of the rows (MJX 2, MuJoCo 1) | 75.0 | 70.0 | 78.0 | 74.0 | 72.5 ± 2.5 | 5.0 "
                      "| 76.0 ± 2.0 | 4.0 |")
  assert "### Seed spread: recipe R" in lines
  assert "Largest range over the seeds in a row: MJX 6.0 points (median 5.0), plain MuJoCo 4.0" in "".join(lines)
  # A row one seed lacks is left out; files of different recipes are refused, naming the field.
  (tmp_path / "seed_groups.json").write_text(json.dumps({"R": {"s0": "a.json", "s2": "c.json"}}))
  assert [l.split(" |")[0] for l in report.seed_spread_lines(tmp_path) if l.startswith("| ")][1:] == [
      "| nominal", "| mean of the rows (MJX 1, MuJoCo 1)"]
  (tmp_path / "d.json").write_text(json.dumps(rec(0.8, 0.7, env_steps_trained=4_000_000)))
  (tmp_path / "seed_groups.json").write_text(json.dumps({"R": {"s0": "a.json", "s3": "d.json"}}))
  with pytest.raises(ValueError, match="env_steps_trained=4000000.*not seeds of one recipe"):
    report.seed_spread_lines(tmp_path)
  (tmp_path / "seed_groups.json").write_text(json.dumps({"R": {"s0": "a.json"}}))
  with pytest.raises(ValueError, match="two or more seeds"):
    report.seed_spread_lines(tmp_path)


_MACHINE_PATH = re.compile(r'(^|[\s"\'=:(])(/(tmp|work|home|root|Users|mnt|var|opt|data)/|[A-Za-z]:\\)')


def _strings(x):
  if isinstance(x, dict):
    for v in x.values():
      yield from _strings(v)
  elif isinstance(x, list):
    for v in x:
      yield from _strings(v)
  elif isinstance(x, str):
    yield x


def test_committed_json_holds_no_machine_paths():
  """Result and checkpoint JSON must be shareable: no absolute path of the machine that made it."""
  files = [f for d in ("results", "checkpoints", "benchmarks") for f in (ROOT / d).rglob("*.json")]
  assert len(files) > 50  # the committed results are there to check
  bad = [(str(f.relative_to(ROOT)), s) for f in files
         for s in _strings(json.loads(f.read_text())) if _MACHINE_PATH.search(s)]
  assert not bad, bad[:5]
  assert _MACHINE_PATH.search("/tmp/grid_cpu/ppo/seed0") and not _MACHINE_PATH.search("runs/x")
