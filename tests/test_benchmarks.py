"""benchmarks/steps_per_second.py and plot_scaling.py on the toy env: every measurement path
(env only, our trainer, Brax's PPO with the device_put_replicated shim, SGD alone), the plan,
the summary's ratios and targets, the markdown and the plot, without compiling MJX."""

import importlib.util
import json
import pathlib

import pytest

from mhsa_clppo import envs
from tests.toy_env import ToyReach, default_config as toy_config

envs.register("ToyReach", ToyReach, toy_config)
ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load(name):
  spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


sps = _load("steps_per_second")
plot_scaling = _load("plot_scaling")


def test_minibatches_divide_both_trainers_batches():
  for n in (1, 4, 8, 16, 64, 4096, 65536):
    m = sps.num_minibatches(n)
    assert n % m == 0 and (n * sps.UNROLL) % m == 0 and m <= 16
  assert sps.num_minibatches(4096) == 16


def test_plan_puts_target_measurements_first():
  args = sps.build_parser().parse_args(["--train-num-envs", "4096", "16384"])
  plan = sps.build_plan(args, gpu=True)
  first = [(p["kind"], p.get("algo"), p["num_envs"]) for p in plan[:4]]
  assert first == [("env", None, 4096), ("train", "mhsa-cl-ppo", 4096), ("train", "brax-ppo", 4096),
                   ("train", "ppo", 4096)]
  envs_sizes = [p["num_envs"] for p in plan if p["kind"] == "env"]
  assert sorted(envs_sizes) == sorted(sps.GPU_ENV_SWEEP)
  assert plan[-1]["num_envs"] == 16384 and plan[-1]["kind"] == "train"
  args = sps.build_parser().parse_args(["--quick", "--skip-brax", "--no-split"])
  plan = sps.build_plan(args, gpu=False)
  assert {p["kind"] for p in plan} == {"env", "train"}
  assert not any(p.get("impl") == "brax" for p in plan)


def test_summary_ratios_and_targets():
  res = [
      {"kind": "env", "impl": "ours", "num_envs": 64, "steps_per_s": 1000.0, "status": "ok"},
      {"kind": "train", "impl": "ours", "algo": "mhsa-cl-ppo", "num_envs": 64, "steps_per_s": 700.0,
       "status": "ok"},
      {"kind": "train", "impl": "brax", "algo": "brax-ppo", "num_envs": 64, "steps_per_s": 500.0,
       "status": "ok"},
      {"kind": "sgd", "impl": "ours", "algo": "mhsa-cl-ppo", "num_envs": 64, "steps_per_s": 1.0,
       "sgd_s_per_update": 64 * 32 / 700.0 / 4, "status": "ok"},
      {"kind": "env", "impl": "ours", "num_envs": 256, "status": "oom"},
  ]
  s = sps.summarize(res, [], {"backend": "gpu", "device": "x"})
  (r,) = s["ratios"]
  assert r["ours_train_over_ours_env"] == pytest.approx(0.7) and r["train_over_env_met"]
  assert r["ours_train_over_brax_train"] == pytest.approx(1.4) and not r["ours_over_brax_met"]
  assert r["sgd_share"] == pytest.approx(0.25)
  assert s["throughput_targets_met"] is False and s["counts"] == {"ok": 4, "oom": 1}
  md = sps.markdown(res, [], s)
  assert "| mhsa-cl-ppo | 64 | 0.70 | met | 1.40 | NOT met |" in md


@pytest.mark.slow
def test_every_measurement_runs_on_the_toy_env(tmp_path):
  common = {"env": "ToyReach", "num_envs": 8, "repeats": 1}
  specs = [dict(common, kind="env", impl="ours", steps=10),
           dict(common, kind="train", impl="ours", algo="ppo", updates=2),
           dict(common, kind="train", impl="brax", algo="brax-ppo", updates=2),
           dict(common, kind="sgd", impl="ours", algo="mhsa-cl-ppo")]
  results = [sps.run_in_process(s) for s in specs]
  for r in results:
    assert r["status"] == "ok", r
    assert r["steps_per_s"] > 0 and r["compile_s"] >= 0
  brax = results[2]
  assert brax["steps_per_call"] == 2 * 8 * sps.UNROLL and brax["num_minibatches"] == 8
  assert brax["batch_size"] == 1
  # Brax's second epoch must not compile again (the shim's sharding matches pmap's outputs).
  assert brax["call_s"][0] < 0.2 * brax["first_epoch_s"]
  out = tmp_path / "r.json"
  out.write_text(json.dumps({"meta": {"device": "cpu", "backend": "cpu"}, "results": results}))
  png = plot_scaling.plot([str(out)], str(tmp_path / "scaling.png"))
  assert png.stat().st_size > 1000


def test_startup_parser_reads_first_log_line(tmp_path, monkeypatch):
  fake = tmp_path / "train.py"
  fake.write_text("import time\nprint('preamble', flush=True)\n"
                  "print('update     5/295 | steps 10,240 |   195 sps | ep_reward 1', flush=True)\n"
                  "time.sleep(60)\n")
  monkeypatch.setattr(sps, "REPO", tmp_path)
  r = sps.train_py_first_update("t", tmp_path, {}, timeout_s=30)
  assert r["status"] == "ok" and r["first_log_s"] < 20 and r["target_met"]


def test_run_plan_stops_a_series_after_oom_and_keeps_the_budget():
  plan = [{"kind": "env", "impl": "ours", "num_envs": n, "steps": 10, "repeats": 1}
          for n in (8, 16, 32, 64)]
  plan.append({"kind": "train", "impl": "ours", "algo": "ppo", "num_envs": 64, "updates": 1,
               "repeats": 1})
  calls = []

  def fake(spec):
    calls.append(spec["num_envs"])
    if spec["num_envs"] >= 16 and spec["kind"] == "env":
      return dict(spec, status="oom", error="RESOURCE_EXHAUSTED: Out of memory")
    return dict(spec, status="ok", steps_per_s=1e3, compile_s=1.0)

  res = sps.run_plan(plan, fake, budget=0.0, t0=0.0, pre={}, info={})
  assert [r["status"] for r in res] == ["ok", "oom", "skipped", "skipped", "ok"]
  assert calls == [8, 16, 64]
  import time
  res = sps.run_plan(plan[:1], fake, budget=10.0, t0=time.perf_counter(), pre={}, info={})
  assert res[0]["status"] == "skipped" and "budget" in res[0]["reason"]
