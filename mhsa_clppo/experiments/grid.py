"""The paper's grid (Tables 4 and 5): every algorithm trained on several seeds at one env-step
budget, each final policy evaluated, one JSON record per algorithm (`scripts/grid.py run`).

`run` writes <results>/<algo>.json (read back by `load`, tabulated by report.py); `export`
copies the best seed's (or any run's) latest checkpoint slim (training/slim.py).
"""

from __future__ import annotations

import json
import pathlib
import time
from typing import Callable, Dict, Optional, Sequence

from mhsa_clppo import utils

ORDER = ["ddpg", "ppo", "mhsa-ppo", "cl-ppo", "mhsa-cl-ppo"]


def physics_of(cfg) -> str:
  """The physics backend a trainer config's env runs on here (the env's `physics`)."""
  from mhsa_clppo import envs  # pylint: disable=import-outside-toplevel
  return envs.load(cfg.env_name, config=cfg.env).physics


def load(results: pathlib.Path) -> Dict[str, dict]:
  """{algo: record} of the <algo>.json files in a results folder, in ORDER."""
  recs = {}
  for algo in ORDER:
    f = pathlib.Path(results) / f"{algo}.json"
    if f.exists():
      recs[algo] = json.loads(f.read_text())
  return recs


def config(algo: str, backend: str, total_steps: int, seed: int, num_envs: Optional[int] = None,
           sets=None, env_sets=None, env: Optional[str] = None):
  """An algo's trainer config in the grid, built as train.py builds one (cli.device_config for
  `env`, default the benchmark on every backend, then the flags, `sets` and `env_sets`)."""
  from mhsa_clppo.training import cli  # pylint: disable=import-outside-toplevel
  over = dict(total_steps=total_steps, seed=seed, **({"num_envs": num_envs} if num_envs else {}))
  cfg = cli.with_overrides(cli.device_config(algo, env, backend), over, sets, env_sets)
  cli.check(cfg)   # a bad setting stops the grid before any run starts
  return cfg


def run(algos: Sequence[str], *, seeds: int, seed: int, total_steps: int, num_envs: Optional[int],
        episodes: int, out: str, results: str, sets=None, env_sets=None, env: Optional[str] = None,
        resume: bool = False, init_from: Optional[str] = None,
        log: Callable[[str], None] = utils.print_now) -> bool:
  """Trains, evaluates and records each of `algos` in turn: `seeds` seeds from `seed`, each to
  `total_steps` env steps in <out>/<algo> (`config`), evaluated on `episodes` episodes,
  recorded in <results>/<algo>.json; a bad setting raises ValueError before anything is
  trained or written. With `resume`, runs that have a checkpoint continue from
  it. With `init_from` (a checkpoint), each new run warm-starts from it (train.py --init-from)
  and trains `total_steps` more. False where SIGINT / SIGTERM stopped training (the runs are
  saved; nothing half-trained is evaluated)."""
  import jax  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import cli  # pylint: disable=import-outside-toplevel

  # Every algo's config first: a bad --set stops the grid (ValueError) before any training.
  cfgs = [config(algo, jax.default_backend(), total_steps, seed, num_envs, sets, env_sets, env)
          for algo in algos]
  utils.enable_compile_cache()
  results = pathlib.Path(results)
  results.mkdir(parents=True, exist_ok=True)
  with cli.stop_signals() as should_stop:
    for cfg in cfgs:
      if not _run_algo(cfg, seeds, episodes, pathlib.Path(out) / str(cfg.algo), results, resume,
                       should_stop, log, init_from):
        return False
  return True


def _run_algo(cfg, seeds: int, episodes: int, out: pathlib.Path, results: pathlib.Path,
              resume: bool, should_stop, log, init_from: Optional[str] = None) -> bool:
  """One algo of `run`: trains its seeds, evaluates them and writes <results>/<algo>.json."""
  import jax  # pylint: disable=import-outside-toplevel
  from mhsa_clppo import config as config_lib, evaluate as ev  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.plotting import read_jsonl  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import checkpoint, run as runner  # pylint: disable=import-outside-toplevel
  algo = str(cfg.algo)
  physics = physics_of(cfg)
  one_by_one = physics == "warp" and seeds > 1
  log(f"=== {algo}: {seeds} seeds x {cfg.total_steps:,} env steps, {physics} physics"
      f"{', seeds one after another' if one_by_one else ''} ===")
  t0 = time.time()
  if one_by_one:
    # MuJoCo Warp trains one seed per run (all worlds of a batch share its contact buffers):
    # the seeds run in turn, in the folders and with the seeds of the vmapped group (seed k
    # of a group is the run --seed seed+k), and the update compiles once for all of them.
    done = []
    for k, d in enumerate(runner.seed_dirs(out, seeds)):
      seed_cfg = config_lib.apply_overrides(cfg, {"seed": cfg.seed + k}, what="trainer config")
      again = resume and checkpoint.latest(d) is not None   # a resume carries its init_from
      done.append(runner.train(seed_cfg, d, resume=again, plot=True, should_stop=should_stop,
                               init_from=None if again else init_from))
      if done[-1]["interrupted"]:
        break
    res, stopped = done[0], done[-1]["interrupted"]
  else:
    again = resume and checkpoint.latest(runner.seed_dirs(out, seeds)[0]) is not None
    res = runner.train(cfg, out, num_seeds=seeds, plot=True, should_stop=should_stop,
                       resume=again, init_from=None if again else init_from)
    stopped = res["interrupted"]
  if stopped:   # SIGINT / SIGTERM: the runs are saved; no evaluation of half-trained policies
    log(f"interrupted: {algo} saved in {out}; continue with `scripts/grid.py run --resume` "
        f"and the same arguments")
    return False
  train_wall = time.time() - t0
  # Env steps trained by this process, all seeds (a resumed run: from where it resumed).
  trained = (sum(r["trained_env_steps"] for r in done) if one_by_one
             else res["trained_env_steps"] * seeds)
  records = []
  for k, d in enumerate(runner.seed_dirs(out, seeds)):
    e = ev.evaluate(str(d), episodes=episodes, seed=1000 + k)
    # One point per update where the run wrote them (run.CURVE_FILE), else one per chunk.
    fine = d / runner.CURVE_FILE
    curve = [{k: r[k] for k in ("env_steps", "episode_reward", "success_rate", "final_success_rate")}
             for r in read_jsonl(fine if fine.exists() else d / "metrics.jsonl")]
    records.append({"seed": cfg.seed + k, "eval": e, "curve": curve,
                    "final_train": {kk: curve[-1][kk] for kk in ("success_rate", "final_success_rate")}})
    steps = "n/a (no success)" if e["avg_steps"] is None else f"{e['avg_steps']:.1f}"
    log(f"  seed {cfg.seed + k}: success {e['success_rate']:.4f} avg_steps {steps}")
  record = {"algo": algo, "seeds": records, "env_steps": res["env_steps"], "num_envs": cfg.num_envs,
            "num_seeds": seeds, "train_wall_s": train_wall,
            # A resumed run: wall time and rate are this process's part, from where it resumed.
            "resumed_at_env_steps": res["resumed_at_env_steps"],
            "train_steps_per_second": trained / max(train_wall, 1e-9),
            "device": jax.devices()[0].device_kind, "physics": physics,
            "episodes": episodes, "init_from": init_from,
            "config": cfg.to_dict()}
  (results / f"{algo}.json").write_text(json.dumps(record, indent=1))
  log(f"wrote {results / f'{algo}.json'}")
  return True


def best_run(algo: str, runs: str, results: str) -> tuple:
  """(run folder of `algo`'s seed with the best evaluation in `results`, a line naming it);
  the grid's runs are in `runs` (`run`'s `out`). ValueError where `results` has no record."""
  from mhsa_clppo.training import run as runner  # pylint: disable=import-outside-toplevel
  rec = load(pathlib.Path(results)).get(algo)
  if rec is None:
    raise ValueError(f"no {algo}.json in {results}; run `scripts/grid.py run` first")
  k = max(range(len(rec["seeds"])), key=lambda i: rec["seeds"][i]["eval"]["success_rate"])
  folder = str(runner.seed_dirs(pathlib.Path(runs) / algo, rec["num_seeds"])[k])
  return folder, (f"best {algo} seed: {rec['seeds'][k]['seed']} "
                  f"({rec['seeds'][k]['eval']['success_rate']:.4f} success) in {folder}")


def export(out: str, root: pathlib.Path, run_dir: Optional[str] = None, best: Optional[str] = None,
           runs: str = "runs/grid", results: Optional[str] = None,
           log: Callable[[str], None] = utils.print_now) -> None:
  """Slim copy (training/slim.py) of `run_dir`'s latest checkpoint, or with `best` of that
  algo's best seed in `results` (`best_run`), in `out`; paths in it relative to `root`.
  ValueError for a bad `out` or no results."""
  from mhsa_clppo.training import slim  # pylint: disable=import-outside-toplevel
  slim.check_out(out)   # before the best seed is looked up: a wrong --out is named first
  if best:
    run_dir, line = best_run(best, runs, results)
    log(line)
  step_dir = slim.write(run_dir, out, root)
  log(f"exported {step_dir} -> {pathlib.Path(out)}")
