"""The benchmark's report: the summary of its result rows (ratios of our training to the env
alone and to Brax's PPO, the SGD share, Warp against JAX physics, each against targets.TARGETS),
the markdown tables, the JSON lines it prints and the JSON file it writes.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import re
import tempfile
import time
from typing import Any, Dict, List, Optional

from mhsa_clppo.bench import measure
from mhsa_clppo.bench.targets import TARGETS


def emit(row: Dict[str, Any]) -> None:
  """One JSON line on stdout (a result row as it comes, the summary last)."""
  print(json.dumps(row), flush=True)


def portable(text: str) -> str:
  """A recorded command or path without this machine's folders (results files are committed)."""
  text = text.replace(str(measure.REPO) + os.sep, "").replace(tempfile.gettempdir() + os.sep, "$TMPDIR/")
  return re.sub(r"(^|\s)/\S*/([^/\s]+\.json)", r"\1\2", text)


def _met(value: Optional[float], target: float) -> Optional[bool]:
  return None if value is None else value >= target


def warp_train_bar(num_envs: int) -> float:
  """MHSA-CL-PPO training on Warp over Warp env-only: the bar at this num_envs."""
  t = TARGETS["warp_train_over_warp_env"]
  return float(t.get("min_at", {}).get(num_envs, t["min"]))


def ceiling_block(ok: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
  """Per num_envs with a Warp ceiling row: the ceiling, the MJX step loop and env-only steps/s
  of the same run, their ratios, and env-only / ceiling against TARGETS["env_over_ceiling"]."""
  rate = {(r["kind"], r["num_envs"]): r["steps_per_s"] for r in ok
          if r["physics"] == "warp" and r["kind"] in ("ceiling", "mjx_step", "env")}
  bar = TARGETS["env_over_ceiling"]["min"]
  out = []
  for n in sorted(n for (k, n) in rate if k == "ceiling"):
    c, x, e = rate[("ceiling", n)], rate.get(("mjx_step", n)), rate.get(("env", n))
    v = None if e is None else e / c
    out.append({"num_envs": n, "ceiling_sps": c, "mjx_step_sps": x, "env_sps": e,
                "mjx_step_over_ceiling": None if x is None else x / c,
                "env_over_mjx_step": None if x is None or e is None else e / x,
                "env_over_ceiling": v, "target": bar, "met": _met(v, bar)})
  return out


def cross_physics(ok: List[Dict[str, Any]]) -> Optional[Dict[str, Any]]:
  """Warp against JAX physics from rows of the same run (None unless both were measured), and
  the MuJoCo Warp targets: TARGETS' warp_train_over_warp_env at each size, and
  warp_train_over_jax_train at its num_envs (this run's, and its fixed reference)."""
  phys = {r["physics"] for r in ok}
  if not {"jax", "warp"} <= phys:
    return None
  env = {(r["physics"], r["num_envs"]): r["steps_per_s"] for r in ok if r["kind"] == "env"}
  train = {(r["physics"], r["algo"], r["num_envs"]): r["steps_per_s"]
           for r in ok if r["kind"] == "train"}
  env_rows = [{"num_envs": n, "warp_env_sps": env[("warp", n)], "jax_env_sps": env[("jax", n)],
               "warp_over_jax": env[("warp", n)] / env[("jax", n)]}
              for n in sorted({n for (_, n) in env}) if ("warp", n) in env and ("jax", n) in env]
  train_rows = []
  for algo, n in sorted({(a, n) for (_, a, n) in train}, key=lambda k: (k[1], k[0])):
    w, j = train.get(("warp", algo, n)), train.get(("jax", algo, n))
    if w is not None and j is not None:
      train_rows.append({"algo": algo, "num_envs": n, "warp_train_sps": w, "jax_train_sps": j,
                         "warp_over_jax": w / j})
  t = TARGETS["warp_train_over_warp_env"]
  algo = t["algo"]
  targets = []
  for n in sorted({n for (p, a, n) in train if p == "warp" and a == algo}):
    w, e = train[("warp", algo, n)], env.get(("warp", n))
    v = None if e is None else w / e
    targets.append({"target": "warp_train_over_warp_env", "algo": algo, "num_envs": n,
                    "value": v, "threshold": warp_train_bar(n), "met": _met(v, warp_train_bar(n))})
  t = TARGETS["warp_train_over_jax_train"]
  algo, n = t["algo"], t["num_envs"]
  w, j = train.get(("warp", algo, n)), train.get(("jax", algo, n))
  v = None if w is None or j is None else w / j
  targets.append({"target": "warp_train_over_jax_train", "algo": algo, "num_envs": n, "value": v,
                  "threshold": t["min"], "met": _met(v, t["min"])})
  v = None if w is None else w / t["reference_sps"]
  targets.append({"target": "warp_train_over_reference_jax_train", "algo": algo, "num_envs": n,
                  "value": v, "threshold": t["min"], "met": _met(v, t["min"]),
                  "reference_sps": t["reference_sps"], "reference": t["reference"]})
  # The measured comparisons decide; the fixed reference (another card, another day) is
  # shown beside them only.
  decided = [t["met"] for t in targets
             if t["target"] != "warp_train_over_reference_jax_train" and t["met"] is not None]
  return {"env": env_rows, "train": train_rows, "targets": targets,
          "targets_met": all(decided) if decided else None}


def brax_bar(algo: str) -> float:
  """The least ratio of `algo`'s training to Brax's PPO's (TARGETS["ours_over_brax"])."""
  bar = TARGETS["ours_over_brax"]
  return bar.get("min_for", {}).get(algo, bar["min"])


def summarize(results: List[Dict[str, Any]], startup: List[Dict[str, Any]],
              info: Dict[str, Any]) -> Dict[str, Any]:
  """The summary row: for each of our training rows its ratios to the env alone and to Brax's
  PPO against TARGETS, and the SGD share of its update; Warp against JAX (cross_physics); the
  train.py start-up against its target; the rows counted by status."""
  ok = [r for r in results if r.get("status") == "ok"]
  env = {(r["physics"], r["num_envs"]): r["steps_per_s"] for r in ok if r["kind"] == "env"}
  train = {(r["physics"], r["algo"], r["num_envs"]): r for r in ok if r["kind"] == "train"}
  sgd = {(r["algo"], r["num_envs"]): r for r in ok   # no physics in it; the default gradients
         if r["kind"] == "sgd" and r.get("mhsa_fused_grad", True)}
  gpu = info.get("backend") not in (None, "cpu")
  ratios = []
  for (phys, algo, n), r in sorted(train.items(), key=lambda kv: (kv[0][2], kv[0][1], kv[0][0])):
    if r["impl"] != "ours":
      continue
    row: Dict[str, Any] = {"physics": phys, "algo": algo, "num_envs": n,
                           "ours_train_sps": r["steps_per_s"]}
    e = env.get((phys, n))
    if e is not None:
      row["ours_env_sps"] = e
      row["ours_train_over_ours_env"] = r["steps_per_s"] / e
      # MHSA-CL-PPO's bar on Warp is higher than every other row's.
      warp_bar = TARGETS["warp_train_over_warp_env"]
      target = (warp_train_bar(n) if (phys, algo) == ("warp", warp_bar["algo"])
                else TARGETS["train_over_env"]["min"])
      row["target_train_over_env"] = target
      row["train_over_env_met"] = row["ours_train_over_ours_env"] >= target
    b = train.get((phys, "brax-ppo", n))
    if b is not None:
      row["brax_train_sps"] = b["steps_per_s"]
      row["ours_train_over_brax_train"] = r["steps_per_s"] / b["steps_per_s"]
      row["target_ours_over_brax"] = brax_bar(algo)
      row["ours_over_brax_met"] = row["ours_train_over_brax_train"] >= row["target_ours_over_brax"]
    s = sgd.get((algo, n))
    if s is not None:
      update_s = n * measure.UNROLL / r["steps_per_s"]
      row["update_s"] = update_s
      row["sgd_s"] = s["sgd_s_per_update"]
      row["sgd_share"] = min(s["sgd_s_per_update"] / update_s, 1.0)
      row["rollout_share"] = 1.0 - row["sgd_share"]
      if e is not None:  # env alone would take this long for the update's env steps
        row["env_only_share"] = min(n * measure.UNROLL / e / update_s, 1.0)
    ratios.append(row)
  ceiling = ceiling_block(ok)
  checks = [v for r in ratios for k, v in r.items() if k.endswith("_met")]
  checks += [r["met"] for r in ceiling if r["met"] is not None]
  st = {r["label"]: r.get("first_log_s") for r in startup}
  st_target = TARGETS["startup_first_update_s"]
  summary = {"summary": True, **info, "targets_are_for": "one GPU", "gpu_run": gpu,
             "physics": sorted({r["physics"] for r in results}),
             "ratios": ratios, "ceiling": ceiling, "cross_physics": cross_physics(ok),
             "startup_first_update_s": st or None,
             "startup_target_s": dict(st_target) if startup else None,
             "startup_cold_met": (st.get("cold") or math.inf) <= st_target["cold_max"] if startup else None,
             "startup_warm_met": (st.get("warm") or math.inf) <= st_target["warm_max"] if startup else None,
             "throughput_targets_met": all(checks) if checks else None,
             "counts": {s: sum(r.get("status") == s for r in results)
                        for s in sorted({r.get("status") for r in results})}}
  return summary



def fmt_num(x, nd=0):
  if x is None or (isinstance(x, float) and not math.isfinite(x)):
    return "-"
  return f"{x:,.{nd}f}"


def mib(x):
  return "-" if x is None else f"{x / 2**20:,.0f}"


def markdown(results: List[Dict[str, Any]], startup: List[Dict[str, Any]],
             summary: Dict[str, Any]) -> str:
  """The tables printed after the JSON lines: every row, the ratios, Warp against JAX and the
  start-up."""
  order = {"ceiling": 0, "mjx_step": 1, "env": 2, "train": 3, "sgd": 4}
  rows = sorted(results, key=lambda r: (order.get(r["kind"], 9), r.get("algo") or "", r["num_envs"],
                                        r["physics"]))
  yn = lambda v: "-" if v is None else ("met" if v else "NOT met")
  env_set = sorted({s for r in results for s in r.get("env_set") or ()})
  lines = [f"Device: {summary.get('device')} ({summary.get('backend')}), jax {summary.get('jax')}"
           + (f"; env config --env-set {', '.join(env_set)}" if env_set else ""), "",
           "| measurement | physics | num_envs | env steps/s | compile s | peak MiB | XLA MiB | status |",
           "|---|---|---:|---:|---:|---:|---:|---|"]
  for r in rows:
    name = (r["kind"] if r["kind"] in ("env", "ceiling", "mjx_step")
            else f"{r['kind']} {r['impl']} {r.get('algo')}")
    if r.get("mhsa_fused_grad") is False:
      name += " (MHSA autodiff)"
    physics = r["physics"] if r["kind"] != "sgd" else "-"
    lines.append(f"| {name} | {physics} | {r['num_envs']} | {fmt_num(r.get('steps_per_s'))} | "
                 f"{fmt_num(r.get('cold_compile_s', r.get('compile_s')), 1)} | {mib(r.get('peak_bytes'))} | "
                 f"{mib(r.get('xla_bytes'))} | {r.get('status')} |")
  if summary["ratios"]:
    lines += ["", "| physics | algo | num_envs | train/env | target | ours/brax | target | "
              "SGD share | env-only share |", "|---|---|---:|---:|---|---:|---|---:|---:|"]
    for r in summary["ratios"]:
      goal = (f">= {r['target_train_over_env']}: {yn(r.get('train_over_env_met'))}"
              if "target_train_over_env" in r else yn(None))
      lines.append(f"| {r['physics']} | {r['algo']} | {r['num_envs']} | "
                   f"{fmt_num(r.get('ours_train_over_ours_env'), 3)} | "
                   f"{goal} | {fmt_num(r.get('ours_train_over_brax_train'), 2)} | "
                   + (f">= {r['target_ours_over_brax']:g}: " if 'target_ours_over_brax' in r else "")
                   + f"{yn(r.get('ours_over_brax_met'))} | {fmt_num(r.get('sgd_share'), 2)} | "
                   f"{fmt_num(r.get('env_only_share'), 2)} |")
  if summary.get("ceiling"):
    lines += ["", "| Warp, same run | num_envs | ceiling steps/s | MJX step loop | env-only | "
              "loop/ceiling | env/loop | env/ceiling | target | status |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in summary["ceiling"]:
      lines.append(f"| physics ceiling | {r['num_envs']} | {fmt_num(r['ceiling_sps'])} | "
                   f"{fmt_num(r['mjx_step_sps'])} | {fmt_num(r['env_sps'])} | "
                   f"{fmt_num(r['mjx_step_over_ceiling'], 2)} | {fmt_num(r['env_over_mjx_step'], 2)} | "
                   f"{fmt_num(r['env_over_ceiling'], 2)} | >= {r['target']:g} | {yn(r['met'])} |")
  x = summary.get("cross_physics")
  if x:
    lines += ["", "| warp / jax, same run | num_envs | warp steps/s | jax steps/s | warp/jax |",
              "|---|---:|---:|---:|---:|"]
    for r in x["env"]:
      lines.append(f"| env only | {r['num_envs']} | {fmt_num(r['warp_env_sps'])} | "
                   f"{fmt_num(r['jax_env_sps'])} | {fmt_num(r['warp_over_jax'], 2)} |")
    for r in x["train"]:
      lines.append(f"| train {r['algo']} | {r['num_envs']} | {fmt_num(r['warp_train_sps'])} | "
                   f"{fmt_num(r['jax_train_sps'])} | {fmt_num(r['warp_over_jax'], 2)} |")
    reference = TARGETS["warp_train_over_jax_train"]["reference_sps"]
    names = {"warp_train_over_warp_env": "warp training / warp env-only",
             "warp_train_over_jax_train": "warp training / jax training (this run)",
             "warp_train_over_reference_jax_train":
                 f"warp training / reference {reference:,.0f} (jax, H200, fixed)"}
    lines += ["", "| Warp target | algo | num_envs | value | target | status |",
              "|---|---|---:|---:|---|---|"]
    for t in x["targets"]:
      lines.append(f"| {names.get(t['target'], t['target'])} | {t['algo']} | {t['num_envs']} | "
                   f"{fmt_num(t['value'], 2)} | >= {t['threshold']:g} | {yn(t['met'])} |")
  if summary["ratios"] or x:
    if summary.get("backend") == "cpu":
      lines.append("\n(The throughput targets are for one GPU; on CPU they are shown for reference.)")
  if startup:
    lines += ["", "| train.py start | first update line after (s) | run.train clock (s) | "
              "target (s) | | status |", "|---|---:|---:|---:|---|---|"]
    for r in startup:
      lines.append(f"| {r['label']} | {fmt_num(r.get('first_log_s'), 1)} | "
                   f"{fmt_num(r.get('in_process_first_update_s'), 1)} | <= {r['target_s']:g} | "
                   f"{'met' if r.get('target_met') else 'NOT met'} | {r['status']} |")
  return "\n".join(lines)


def write_json(path: str, meta: Dict[str, Any], results: List[Dict[str, Any]],
               startup: List[Dict[str, Any]], precompiled: List[Dict[str, Any]],
               summary: Dict[str, Any]) -> None:
  """{meta, results, startup, precompile, summary} to `path` (its folder made); `meta` gets the
  per-update settings and the time added."""
  out = pathlib.Path(path)
  out.parent.mkdir(parents=True, exist_ok=True)
  meta = {**meta, "unroll_length": measure.UNROLL, "num_minibatches": measure.MINIBATCHES,
          "num_epochs": measure.EPOCHS, "time": time.strftime("%Y-%m-%d %H:%M:%S")}
  out.write_text(json.dumps({"meta": meta, "results": results, "startup": startup,
                             "precompile": precompiled, "summary": summary}, indent=1) + "\n")
