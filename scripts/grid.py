#!/usr/bin/env python
"""Reproduce the paper's Tables 4 and 5: train every algorithm on several seeds, evaluate each
final checkpoint on 10,000 episodes, and regenerate docs/results.md and the learning curves.

  # all five rows, 3 seeds each (vmapped in one process per algo), same env-step budget
  python scripts/grid.py run --algos ddpg ppo mhsa-ppo cl-ppo mhsa-cl-ppo --seeds 3 \
      --total-steps 30000000 --num-envs 4096 --out runs/grid
  # the grid may run in parts (one algo per call); each part writes results/grid/<algo>.json;
  # --resume continues runs cut short (SIGTERM saves the last update). On MuJoCo Warp physics the
  # seeds train one after another (Warp trains one seed per run), elsewhere vmapped.
  python scripts/grid.py report                    # docs/results.md + docs/results_curves.png
  # one --results folder per env-step budget (default: results/grid_bench/*/, side by side)
  python scripts/grid.py report --results results/grid_bench/10m results/grid_bench/20m
  python scripts/grid.py export --best mhsa-cl-ppo --out checkpoints/mhsa-cl-ppo  # best seed

Everything in the report comes from the results JSON (the budgets' folders, results/robustness/,
results/grid_dr/, the appendix's results/grid/) and their NOTES.md: no number is typed in.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

from mhsa_clppo.experiments import grid, report

ROOT = pathlib.Path(__file__).resolve().parents[1]


def cmd_run(args) -> int:
  os.environ.setdefault("XLA_FLAGS", "--xla_gpu_triton_gemm_any=true")
  try:
    done = grid.run(args.algos, seeds=args.seeds, seed=args.seed, total_steps=args.total_steps,
                    num_envs=args.num_envs, episodes=args.episodes, out=args.out,
                    results=args.results, sets=args.set, env_sets=args.env_set, env=args.env,
                    resume=args.resume, init_from=args.init_from)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0 if done else 130


def cmd_report(args) -> int:
  try:
    doc, fig = report.write(ROOT, results=args.results, doc=args.doc, appendix=args.appendix,
                            robustness=args.robustness, transfer=args.transfer, notes=args.notes)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"wrote {doc} and {fig}")
  return 0


def cmd_export(args) -> int:
  """Slim copy of a run's latest checkpoint for evaluation: the env batch cut to one env."""
  try:
    grid.export(args.out, ROOT, run_dir=args.run, best=args.best, runs=args.runs,
                results=args.results)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = p.add_subparsers(dest="cmd", required=True)
  r = sub.add_parser("run", help="train + evaluate algorithms, write results/grid/<algo>.json")
  r.add_argument("--algos", nargs="+", default=grid.ORDER, choices=grid.ORDER,
                 help="the rows to train, in this order (default: all five)")
  r.add_argument("--seeds", type=int, default=3,
                 help="seeds per row: seed..seed+N-1 (vmapped on MJX-JAX, in turn on MuJoCo Warp)")
  r.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
  r.add_argument("--total-steps", type=int, default=30_000_000, help="env steps per seed")
  r.add_argument("--num-envs", type=int, default=None,
                 help="parallel envs per seed (default: the trainer's, 64 CPU / 4096 GPU)")
  r.add_argument("--episodes", type=int, default=10_000,
                 help="evaluation episodes per seed (MJX-JAX, deterministic policy, seed 1000 + k for the k-th seed)")
  r.add_argument("--out", default="runs/grid", help="runs folder: <out>/<algo>[/seed<k>]")
  r.add_argument("--results", default=str(ROOT / "results" / "grid"),
                 help="where <algo>.json goes (default results/grid)")
  r.add_argument("--set", action="append", metavar="KEY=VALUE", help="trainer config override")
  r.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="env config override by dotted key (= --set env.KEY=VALUE)")
  r.add_argument("--env", default=None, help="registered env name (default: the benchmark env)")
  r.add_argument("--resume", action="store_true",
                 help="continue each algo's runs from their latest checkpoints (where they have "
                      "one) up to --total-steps, e.g. over several short GPU jobs")
  r.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                 help="warm-start every new run from this checkpoint (train.py --init-from: "
                      "networks, optimisers, normaliser, curriculum phase) and train "
                      "--total-steps more; a --resume keeps the source it started from")
  g = sub.add_parser("report", help="docs/results.md + docs/results_curves.png from the results JSON")
  g.add_argument("--results", nargs="+", default=None, metavar="FOLDER",
                 help="results folders, one per env-step budget (default: every folder under "
                      "results/grid_bench/)")
  g.add_argument("--appendix", default=None,
                 help="an older grid's folder to summarise at the end ('' for none)")
  g.add_argument("--doc", default=None, help="markdown to write")
  g.add_argument("--robustness", default=None,
                 help="folder of scripts/robustness.py JSON: benchmark-*.json become a table, "
                      "seed_groups.json's groups a seed-spread table each ('' for none)")
  g.add_argument("--transfer", default=None,
                 help="folder of <budget>/transfer.json (policies trained on ...DR and on the "
                      "benchmark, evaluated on both) to tabulate ('' for none)")
  g.add_argument("--notes", default=None,
                 help="markdown appended to the report (the analysis)")
  e = sub.add_parser("export", help="slim, committable copy of a run's latest checkpoint")
  w = e.add_mutually_exclusive_group(required=True)
  w.add_argument("--run", help="a run directory (one seed's) to export")
  w.add_argument("--best", choices=grid.ORDER, metavar="ALGO",
                 help="export the seed of ALGO with the best evaluation in --results")
  e.add_argument("--runs", default="runs/grid", help="where `run --out` put the runs (--best)")
  e.add_argument("--results", default=str(ROOT / "results" / "grid"))
  e.add_argument("--out", required=True)
  args = p.parse_args(argv)
  return {"run": cmd_run, "report": cmd_report, "export": cmd_export}[args.cmd](args)


if __name__ == "__main__":
  sys.exit(main())
