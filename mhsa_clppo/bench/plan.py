"""The benchmark's plan and how it runs: the ordered measurement specs (what the targets need
first), each run in this process or in a worker process of its own (its own peak memory, safe
from an OOM), compiled ahead `parallel` at a time into a fresh XLA cache on a GPU, within a time
budget (what would end past it is skipped); after an OOM or a timeout the larger sizes of that
series are skipped.

`python -m mhsa_clppo.bench.plan SPEC_JSON` is a worker: it measures one spec and prints its row
on a line that starts with RESULT_TAG.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional

from mhsa_clppo.bench import measure, report, startup

CPU_ENV_SWEEP = (1, 4, 16, 64, 256)
QUICK_ENV_SWEEP = (4, 64, 256)   # each size is one more MJX compile, ~45 s on 2 cores
GPU_ENV_SWEEP = (1024, 4096, 8192, 16384, 32768, 65536)
CPU_TRAIN_SWEEP = (64,)
GPU_TRAIN_SWEEP = (4096, 16384)
OURS_ALGOS = ("mhsa-cl-ppo", "ppo")
GPU_TIME_BUDGET_S = 420.0
RESULT_TAG = "@@RESULT@@ "
ENV_KINDS = ("env", "ceiling", "mjx_step")   # rows of env steps without learning
OOM_PATTERNS = ("RESOURCE_EXHAUSTED", "Out of memory", "out of memory", "OOM when allocating")


def is_oom(text: str) -> bool:
  return any(p in text for p in OOM_PATTERNS)


class Worker:
  """One measurement in a child process; its output goes to files (no pipe to fill up)."""

  def __init__(self, spec: Dict[str, Any], env: Dict[str, str], timeout_s: float):
    self.spec, self.timeout_s = spec, timeout_s
    self.out = tempfile.TemporaryFile("w+")
    self.err = tempfile.TemporaryFile("w+")
    cmd = [sys.executable, "-m", "mhsa_clppo.bench.plan", json.dumps(spec)]
    self.t0 = time.perf_counter()
    self.proc = subprocess.Popen(cmd, cwd=measure.REPO, env=env, stdout=self.out,
                                 stderr=self.err, text=True)

  def done(self) -> bool:
    if self.proc.poll() is None and time.perf_counter() - self.t0 > self.timeout_s:
      self.proc.kill()
      self.proc.wait()
      self.timed_out = True
    return self.proc.poll() is not None

  def result(self) -> Dict[str, Any]:
    self.proc.wait()
    self.out.seek(0)
    self.err.seek(0)
    stdout, stderr = self.out.read(), self.err.read()[-3000:]
    self.out.close()
    self.err.close()
    if getattr(self, "timed_out", False):
      return dict(self.spec, status="timeout", error=f"worker ran past {self.timeout_s:.0f} s")
    for line in reversed(stdout.splitlines()):
      if line.startswith(RESULT_TAG):
        return json.loads(line[len(RESULT_TAG):])
    return dict(self.spec, status="oom" if is_oom(stderr) else "error",
                error=f"worker exit {self.proc.returncode}: {stderr[-1500:]}")


def run_isolated(spec: Dict[str, Any], timeout_s: float, env: Dict[str, str]) -> Dict[str, Any]:
  w = Worker(spec, env, timeout_s)
  while not w.done():
    time.sleep(0.2)
  return w.result()


def spec_key(spec: Dict[str, Any]) -> tuple:
  return (spec["kind"], spec.get("impl"), spec.get("algo"), spec["num_envs"], spec.get("steps"),
          spec.get("updates"), spec.get("physics"), spec.get("mhsa_fused_grad"),
          tuple(spec.get("env_set") or ()))


def precompile(plan: List[Dict[str, Any]], parallel: int, cache_dir: str, env: Dict[str, str],
               timeout_s: float, deadline: float = math.inf) -> Dict[tuple, Dict[str, Any]]:
  """Compiles the env and training programs `parallel` at a time into a shared XLA cache.

  Ours are compiled ahead of time from abstract shapes (no device memory); Brax's trainer cannot
  be, so it runs one untimed epoch. The measurements then load the programs from the cache and
  run one after another, alone on the device. No new compile starts after `deadline`
  (perf_counter): those programs compile in their own measurement.
  """
  env = dict(env, XLA_PYTHON_CLIENT_PREALLOCATE="false")  # several processes share the device
  # In the plan's order (what the targets need first): past the deadline, what is left to
  # compile in line is what the time budget would skip first anyway.
  todo = [dict(s, compile_only=True, cache_dir=cache_dir) for s in plan
          if s["kind"] in ("env", "train")]
  warp = [s for s in todo if s.get("physics") == "warp"]
  if warp:  # Warp's own kernels, first: beside the XLA compiles, not in the first measurement
    todo.insert(0, {"kind": "warp_kernels", "impl": "ours", "num_envs": 2, "env": warp[0]["env"],
                    "physics": "warp", "env_set": warp[0].get("env_set", []),
                    "cache_dir": cache_dir})
  running: List[Worker] = []
  out: Dict[tuple, Dict[str, Any]] = {}
  while todo or running:
    if time.perf_counter() > deadline:
      todo = []
    while todo and len(running) < parallel:
      running.append(Worker(todo.pop(0), env, timeout_s))
    time.sleep(0.5)
    for w in [w for w in running if w.done()]:
      running.remove(w)
      r = w.result()
      out[spec_key(w.spec)] = r
      report.emit({"precompile": r.get("status"), **{k: r.get(k) for k in
            ("kind", "impl", "algo", "physics", "num_envs", "cold_compile_s", "error")}})
  return out


def precompile_share(plan: List[Dict[str, Any]], budget: float) -> List[Dict[str, Any]]:
  """The specs worth compiling ahead: with a time budget, only the leading env/train ones whose
  measurements (estimated as precompiled) fit in half of it. Compiling the whole sweep first
  can eat the budget that its first, most wanted, measurements needed (an H100 run with a 270 s
  budget spent ~170 s compiling 20 programs and then skipped Warp training)."""
  todo = [s for s in plan if s["kind"] in ("env", "train")]
  if not budget:
    return todo
  keep, total = [], 0.0
  for s in todo:
    total += estimate_s(s, [], precompiled=True)
    if keep and total > 0.5 * budget:
      break
    keep.append(s)
  return keep


def run_plan(plan: List[Dict[str, Any]], runner, budget: float, t0: float,
             pre: Dict[tuple, Dict[str, Any]], info: Dict[str, Any]) -> List[Dict[str, Any]]:
  """Runs the plan in order; after an OOM or a timeout, larger sizes of that series are skipped,
  and with a time budget, measurements that would end past it are skipped."""
  results: List[Dict[str, Any]] = []
  stopped: Dict[tuple, tuple] = {}   # (kind, impl, algo) -> (num_envs, why)
  for spec in plan:
    series = (spec["kind"], spec["impl"], spec.get("algo"), spec.get("physics"),
              tuple(spec.get("env_set") or ()))
    p = pre.get(spec_key(spec))
    if p is not None and p.get("status") != "compiled":
      p = None  # the precompile failed (perhaps only beside the others): compile alone
    if series in stopped and spec["num_envs"] > stopped[series][0]:
      r = dict(spec, status="skipped", reason=f"after {stopped[series][1]} at {stopped[series][0]} envs")
    elif budget and time.perf_counter() - t0 + estimate_s(spec, results, p is not None) > budget:
      r = dict(spec, status="skipped", reason=f"time budget {budget:.0f} s")
    else:
      r = runner(spec)
      if p is not None and p.get("cold_compile_s") is not None:
        r["cold_compile_s"] = p["cold_compile_s"]
        r["compile_note"] = "cold_compile_s: parallel precompile; compile_s: with its cache"
    if r.get("status") in ("oom", "timeout"):
      stopped[series] = (spec["num_envs"], r["status"])
    r.pop("cache_dir", None)
    r.setdefault("device", info.get("device"))
    r.setdefault("backend", info.get("backend"))
    results.append(r)
    report.emit(r)
  return results


def run_in_process(spec: Dict[str, Any]) -> Dict[str, Any]:
  """measure.run(spec), an exception recorded in the row (status "oom" or "error")."""
  try:
    return measure.run(spec)
  except Exception as e:
    text = f"{type(e).__name__}: {e}"
    return dict(spec, status="oom" if is_oom(text) else "error", error=text[-2000:])


def worker_main(spec_json: str) -> int:
  """A worker process: the row of one spec on a RESULT_TAG line (an error is recorded in it)."""
  print(RESULT_TAG + json.dumps(run_in_process(json.loads(spec_json))), flush=True)
  return 0


def env_steps_for(num_envs: int, target: int) -> int:
  return int(min(200, max(10, round(target / num_envs))))


def updates_for(num_envs: int, target: int) -> int:
  return max(1, round(target / (num_envs * measure.UNROLL)))


def build_plan(args, gpu: bool, backends: Optional[List[Optional[str]]] = None) -> List[Dict[str, Any]]:
  """Ordered by what the targets need first, then the env sweep, then more train sizes.

  backends: the physics backends to measure (default: resolve_physics(args.physics, args.env));
  each env and training row is measured once per backend, one after the other at each size, so
  that a time budget leaves whole comparisons. The SGD phase runs no physics: measured once.
  """
  if backends is None:
    backends = measure.resolve_physics(args.physics, args.env)
  env_sweep = list(args.num_envs or (GPU_ENV_SWEEP if gpu else
                                     (QUICK_ENV_SWEEP if args.quick else CPU_ENV_SWEEP)))
  train_sweep = list(args.train_num_envs or (GPU_TRAIN_SWEEP if gpu else CPU_TRAIN_SWEEP))
  if args.no_env:
    env_sweep = []
  if args.no_train:
    train_sweep = []
  env_target = args.env_steps_per_call or (500_000 if gpu else (4_000 if args.quick else 20_000))
  train_target = 250_000 if gpu else 2_048
  rep = args.repeats

  def tag(spec, physics):   # "n/a": an env without a physics setting
    return dict(spec, physics=physics or "n/a")

  def env_spec(n, physics):
    return tag({"kind": "env", "impl": "ours", "num_envs": n,
                "steps": args.steps or env_steps_for(n, env_target), "repeats": rep,
                "actions": args.env_actions}, physics)

  def env_specs(n, physics):
    """Env-only at n; on Warp first the physics ceiling and the env's physics call alone (the
    same steps), so that every env-only row has its ceiling from the same run."""
    e = env_spec(n, physics)
    if physics != "warp" or getattr(args, "no_ceiling", False):
      return [e]
    return [dict(e, kind="ceiling", impl="mujoco_warp"), dict(e, kind="mjx_step", impl="mjx"), e]

  def train_spec(n, trainer, algo, physics):
    return tag({"kind": "train", "impl": trainer, "algo": algo, "num_envs": n,
                "updates": args.updates or updates_for(n, train_target), "repeats": rep}, physics)

  def train_specs(n, with_env):
    """At size n: per backend env-only (with_env) and MHSA-CL-PPO, then Brax's, then our PPO."""
    specs = []
    for physics in backends:
      if with_env:
        specs += env_specs(n, physics)
      specs.append(train_spec(n, "ours", OURS_ALGOS[0], physics))
    if not args.skip_brax:
      specs += [train_spec(n, "brax", "brax-ppo", physics) for physics in backends]
    if not args.skip_ppo:
      specs += [train_spec(n, "ours", OURS_ALGOS[1], physics) for physics in backends]
    return specs

  plan: List[Dict[str, Any]] = []
  primary = train_sweep[0] if train_sweep else None
  if primary is not None:
    plan += train_specs(primary, primary in env_sweep)
    if not args.no_split:
      algos = OURS_ALGOS if not args.skip_ppo else OURS_ALGOS[:1]
      for a in algos:
        plan.append(tag({"kind": "sgd", "impl": "ours", "algo": a, "num_envs": primary,
                         "repeats": rep}, backends[0]))
        if a == OURS_ALGOS[0] and args.sgd_autodiff:   # beside it, so a time budget keeps both
          plan.append(dict(plan[-1], mhsa_fused_grad=False))
  plan += [s for n in sorted(env_sweep) if n != primary for physics in backends
           for s in env_specs(n, physics)]
  for n in train_sweep[1:]:
    with_env = n in env_sweep and all(p["num_envs"] != n or p["kind"] != "env" for p in plan)
    plan += train_specs(n, with_env)
  for spec in plan:
    spec["env"] = args.env
    spec["env_set"] = list(getattr(args, "env_set", None) or [])   # 'KEY=VALUE' strings
  return plan


def estimate_s(spec: Dict[str, Any], done: List[Dict[str, Any]], precompiled: bool = False) -> float:
  """Rough seconds for a measurement from what similar ones took."""
  same = [r for r in done if r.get("status") == "ok" and r["kind"] == spec["kind"]
          and r.get("impl") == spec.get("impl") and r.get("physics") == spec.get("physics")]
  if not same:
    if precompiled:
      return {"env": 25.0, "train": 35.0}.get(spec["kind"], 20.0)
    return {"env": 45.0, "train": 90.0, "sgd": 15.0, "ceiling": 20.0}.get(spec["kind"], 60.0)
  last = same[-1]
  compile_s = max(r["compile_s"] for r in same)
  calls = 1 + spec.get("repeats", 3)
  if spec["kind"] in ENV_KINDS:
    steps = spec["num_envs"] * spec["steps"]
  elif spec["kind"] == "train":
    steps = spec["num_envs"] * measure.UNROLL * spec["updates"]
  else:
    steps = spec["num_envs"] * measure.UNROLL
  return compile_s + calls * steps / max(last["steps_per_s"], 1e-9) + 8.0



def run(args) -> int:
  """The whole benchmark for steps_per_second.py's parsed arguments: the train.py start-up
  first, then the plan, the summary line and the tables on stdout, and the JSON file (--out)."""
  if os.environ.get("JAX_PLATFORMS", "") != "cpu":
    os.environ.setdefault("XLA_FLAGS", "--xla_gpu_triton_gemm_any=true")
  if args.compile_cache:
    from mhsa_clppo import utils  # pylint: disable=import-outside-toplevel
    utils.enable_compile_cache()
  if args.mhsa_xla:
    os.environ[measure.XLA_MHSA_ENV] = "1"
  if args.repeats is None:
    args.repeats = 2 if args.quick else 3
  if args.isolate is None:
    args.isolate = not args.quick
  args.env_set = list(getattr(args, "env_set", None) or [])
  t_begin = time.perf_counter()
  worker_env = measure.repo_on_path(dict(os.environ))
  # The start-up first, while this process holds no accelerator memory.
  runs_startup = (args.quick or args.train_py_startup) and not args.no_startup
  startup_rows = startup.run_startup(args) if runs_startup else []

  if args.isolate:  # this process only looks at the device; the workers allocate
    os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
  info = measure.device_info()
  gpu = info["backend"] != "cpu"
  budget = args.time_budget if args.time_budget is not None else (GPU_TIME_BUDGET_S if gpu else 0.0)
  backends = measure.resolve_physics(args.physics, args.env)
  resolved = {req: (backends[0] if backends == [None] else
                    measure.resolve_physics([req], args.env)[0]) or "n/a" for req in args.physics}
  print(f"physics: {', '.join(f'{k} -> {v}' for k, v in resolved.items())} on {info['device']} "
        f"({info['backend']})" + ("" if measure.env_has_physics(args.env)
                                  else f"; {args.env} has no physics setting")
        + "".join(f"; --env-set {s}" for s in args.env_set),
        file=sys.stderr, flush=True)
  plan = build_plan(args, gpu, backends)
  print(json.dumps({"physics": resolved, "env_set": args.env_set,
                    "plan": [{k: v for k, v in s.items() if k != "repeats"} for s in plan],
                    "isolate": args.isolate, "time_budget_s": budget or None, **info}), flush=True)

  parallel = args.precompile if args.precompile is not None else (
      min(8, max(1, (os.cpu_count() or 1) // 2)) if gpu and args.isolate else 0)
  if parallel and not args.isolate:
    print("warning: --precompile needs --isolate; compiling in line", file=sys.stderr)
    parallel = 0
  t_meas = time.perf_counter()
  with tempfile.TemporaryDirectory(prefix="sps-xla-") as cache_dir:
    pre: Dict[tuple, Dict[str, Any]] = {}
    if parallel:
      plan = [dict(s, cache_dir=cache_dir) for s in plan]
      pre = precompile(precompile_share(plan, budget), parallel, cache_dir, worker_env,
                       args.measure_timeout,
                       deadline=t_meas + 0.5 * budget if budget else math.inf)

    def timeout_s():  # a hung worker must not eat the budget of the whole sweep
      if not budget:
        return args.measure_timeout
      return min(args.measure_timeout, max(60.0, budget - (time.perf_counter() - t_meas) + 60.0))

    runner = ((lambda s: run_isolated(s, timeout_s(), worker_env)) if args.isolate
              else run_in_process)
    results = run_plan(plan, runner, budget, t_meas, pre, info)

  summary = report.summarize(results, startup_rows, info)
  summary.update(wall_s=time.perf_counter() - t_begin, precompile_parallel=parallel,
                 time_budget_s=budget or None)
  report.emit(summary)
  print()
  print(report.markdown(results, startup_rows, summary))
  if args.out:
    meta = {**info, "argv": [report.portable(a) for a in sys.argv[1:]], "isolate": args.isolate,
            "compile_cache": args.compile_cache,
            "physics": [b or "n/a" for b in backends], "physics_requested": resolved,
            "env_set": args.env_set}
    # The ahead-of-time compiles too: their cold times (Warp's kernels among them) are a cost a
    # fresh machine pays once, which the measurements, loading them from the cache, do not show.
    precompiled = [{k: v for k, v in r.items() if k != "cache_dir"} for r in pre.values()]
    report.write_json(args.out, meta, results, startup_rows, precompiled, summary)
  return 0


if __name__ == "__main__":
  sys.exit(worker_main(sys.argv[1]))
