"""The scaling plot: env steps/s against num_envs (log-log) from steps_per_second.py result
files, one colour per file (device), one line style per measurement, or per physics backend
when the rows have more than one (benchmarks/plot_scaling.py says more).
"""

from __future__ import annotations

import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SERIES = (  # (label, predicate, line style, marker)
    ("physics ceiling (raw MuJoCo Warp)", lambda r: r["kind"] == "ceiling", "-", "*"),
    ("MJX step loop (no env logic)", lambda r: r["kind"] == "mjx_step", "-", "x"),
    ("env only", lambda r: r["kind"] == "env" and r.get("actions", "uniform") == "uniform", "-", "o"),
    ("env only, N(0, 0.6) actions", lambda r: r["kind"] == "env" and r.get("actions") == "gaussian",
     "-", "."),
    ("train: ours MHSA-CL-PPO", lambda r: r["kind"] == "train" and r.get("algo") == "mhsa-cl-ppo", "--", "s"),
    ("train: ours PPO", lambda r: r["kind"] == "train" and r.get("algo") == "ppo", "-.", "^"),
    ("train: Brax PPO", lambda r: r["kind"] == "train" and r.get("impl") == "brax", ":", "D"),
)


PHYSICS_STYLE = {"jax": ("-", "full"), "warp": ("--", "none")}   # line style, marker fill
OTHER_PHYSICS_STYLE = (":", "full")


def load(path: str):
  data = json.loads(pathlib.Path(path).read_text())
  meta = data.get("meta", {})
  device, backend = meta.get("device", "?"), meta.get("backend", "?")
  label = backend.upper() if device.lower() == backend.lower() else f"{device}"
  return label, data.get("results", [])


def plot(paths, out: str, title: str = "") -> pathlib.Path:
  fig, ax = plt.subplots(figsize=(10.5, 5.5))
  colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  drawn = 0
  loaded = [load(p) for p in paths]
  labels = [lab for lab, _ in loaded]
  backends = sorted({r["physics"] for _, results in loaded for r in results})
  by_physics = len(backends) > 1   # else today's styles, one per measurement
  for i, (path, (label, results)) in enumerate(zip(paths, loaded)):
    if labels.count(label) > 1:  # two files from the same kind of device: name the files
      label = f"{label} [{pathlib.Path(path).stem}]"
    color = colors[i % len(colors)]
    for phys in backends:
      for name, pred, ls, marker in SERIES:
        sel = [r for r in results if pred(r) and r["physics"] == phys]
        fill = "full"
        if by_physics:
          ls, fill = PHYSICS_STYLE.get(phys, OTHER_PHYSICS_STYLE)
          name = f"{name} [{phys}]"
        pts = sorted((r["num_envs"], r["steps_per_s"]) for r in sel if r.get("status") == "ok")
        if pts:
          xs, ys = zip(*pts)
          ax.plot(xs, ys, ls, marker=marker, fillstyle=fill, color=color, label=f"{label}: {name}")
          drawn += 1
        ooms = [r["num_envs"] for r in sel if r.get("status") == "oom"]
        if ooms and pts:
          ax.plot(ooms, [pts[-1][1]] * len(ooms), "x", color=color, markersize=10,
                  label=f"{label}: {name} OOM")
  if not drawn:
    raise SystemExit("no finished measurements in " + ", ".join(paths))
  ax.set_xscale("log", base=2)
  ax.set_yscale("log")
  ax.set_xlabel("num_envs (parallel envs)")
  ax.set_ylabel("env steps per second")
  ax.set_title(title or "UnderactuatedHandCubeFlip throughput")
  ax.grid(True, which="both", alpha=0.3)
  ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
  fig.tight_layout()
  out_path = pathlib.Path(out)
  out_path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(out_path, dpi=130)
  plt.close(fig)
  return out_path
