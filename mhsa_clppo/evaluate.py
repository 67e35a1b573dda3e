"""Evaluate a trained policy from its orbax checkpoint: the paper's 10,000-episode success table
(Tables 4 and 5), a video of a few episodes and the MHSA attention map.

  python -m mhsa_clppo.evaluate --checkpoint runs/mhsa-cl-ppo-s0            # 10,000 episodes
  python -m mhsa_clppo.evaluate --checkpoint runs/x --episodes 1000 --json  # + JSON last line
  python -m mhsa_clppo.evaluate --checkpoint runs/x --video flip.gif --attention attention.png
  python -m mhsa_clppo.evaluate --checkpoint runs/x --backend mujoco        # plain MuJoCo, 200 eps

Exit codes: 0; 2 bad input (one line on stderr, before any episode runs and with nothing
written: every output path is checked first); 74 a file could not be written (a full disk):
one line, no file left half-written; 1 the video could not be rendered. The table, and the
JSON, come before the media files, so a media failure loses neither.

--checkpoint takes a train.py --out folder (its latest step), its checkpoints/ folder or one
step folder. The agent is rebuilt from the checkpoint's saved config alone (the trainer's
default_config(algo) updated with it), the policy restored, and it (the trainer module's
`make_policy`) run on N fresh episodes of the env named in the config, always
with the env's final success criterion (the held rule: delta_align > 0.9 with the cube at rest on
the hand for hold_steps control steps; the table's first lines say it). An episode ends on success,
drop, blow-up or the env's time limit (episode_length control steps). Episode i's start state and
action noise depend only on (seed, i): the same seed gives the same numbers, --num-envs changes
them at most through float rounding of batched maths, and the two backends start episode i from
the same state. On a GPU, evaluate turns on --xla_gpu_deterministic_ops (MJX's scatter-adds are
otherwise order-dependent) and uses full float32 matrix products (--matmul-precision; JAX's
default TF32 shifts the physics and the success rate by several points).

Backends (mhsa_clppo/episodes.py): mjx (default) runs --num-envs episodes at a time batched on
the device; mujoco steps the env's plain-MuJoCo twin (float64) on one CPU core, a cross-check of
the MJX physics that does not scale with a device, so its default is 200 episodes. Video,
thumbnail and attention map: mhsa_clppo/media.py. Loading: mhsa_clppo/training/loading.py.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import re
import sys
import time
from typing import Any, Callable, Dict, List, Optional


def _setup_xla() -> bool:
  """Deterministic GPU ops: MJX's scatter-adds are otherwise atomic, so their float sums (and
  then borderline episodes) change from run to run; measured on an H100, 6,171 vs 6,202
  successes in 10,000 for the same seed. XLA reads the flag only when JAX starts its backends,
  so it is in force only if they had not started when this module was imported (a trainer in
  the same process, e.g. scripts/grid.py run, starts them first) or the caller had set it.
  Returns whether it is in force."""
  flags = os.environ.get("XLA_FLAGS", "")
  # XLA's boolean flags: bare (true) or =true/=false; the last occurrence wins.
  given = re.findall(r"--xla_gpu_deterministic_ops(?:=(\w+))?(?!\w)", flags)
  if given:   # the caller's choice stands
    return given[-1] in ("", "true", "1")
  os.environ["XLA_FLAGS"] = (flags + " --xla_gpu_deterministic_ops=true").strip()
  return not _backends_started()


def _backends_started() -> bool:
  if "jax" not in sys.modules:
    return False
  try:
    from jax._src import xla_bridge  # pylint: disable=import-outside-toplevel
    return bool(xla_bridge.backends_are_initialized())
  except (ImportError, AttributeError):   # a JAX without it: assume started, i.e. not in force
    return True


DETERMINISTIC_GPU_OPS = _setup_xla()
import jax  # noqa: E402
import numpy as np  # noqa: E402

from mhsa_clppo import episodes as runners, media, utils  # noqa: E402
from mhsa_clppo.episodes import DROPPED, OUTCOME_NAMES, SUCCESS, TIMEOUT, UNSTABLE  # noqa: E402
from mhsa_clppo.training import checkpoint, loading  # noqa: E402
from mhsa_clppo.training.loading import Loaded, load  # noqa: E402,F401  (public API)

BACKENDS = ("mjx", "mujoco")
DEFAULT_EPISODES = {"mjx": 10_000, "mujoco": 200}
VIDEO_EXTS = (".gif", ".mp4")
MATMUL_PRECISIONS = ("highest", "default")
# What stops an evaluation with a one-line message (the CLI prints it and exits 2).
ERRORS = (checkpoint.CheckpointError, loading.LoadError, runners.RunnerError, media.RenderError,
          ValueError)


class EvaluationError(Exception):
  """Anything that stops an evaluation, with a one-line message for the user."""


def default_num_envs(backend: str = "mjx") -> int:
  """Episodes run at once: 10,000 on an accelerator, 1,000 on a CPU (mjx); 50 with mujoco."""
  if backend == "mujoco":
    return 50
  return 1000 if jax.default_backend() == "cpu" else 10_000


def start_region(env) -> Optional[Dict[str, Any]]:
  """The env's start distribution (config.init), so that a result says which region it is on."""
  init = getattr(getattr(env, "config", None), "init", None)
  if init is None:
    return None
  return {k: (list(v) if isinstance(v, (tuple, list)) else v) for k, v in init.to_dict().items()}


def wilson_interval(k: int, n: int, z: float = 1.959964) -> List[float]:
  """95% Wilson score interval of a binomial proportion k/n."""
  if n <= 0:
    return [0.0, 1.0]
  p = k / n
  denom = 1.0 + z * z / n
  centre = (p + z * z / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
  return [max(0.0, centre - half), min(1.0, centre + half)]


# --- metrics -----------------------------------------------------------------------------------
def summarize(per_episode: Dict[str, np.ndarray]) -> Dict[str, Any]:
  """The table from per-episode arrays (outcome, length, ret, final_align)."""
  outcome = np.asarray(per_episode["outcome"])
  n = int(outcome.size)
  succ = outcome == SUCCESS
  k = int(succ.sum())
  lengths = np.asarray(per_episode["length"])
  rate = lambda code: float(np.mean(outcome == code)) if n else 0.0
  paper = int(np.sum(per_episode["paper"]))
  stays = {}
  for key, col in (("stays_flipped_rate", "stays"), ("stays_flipped_rate_policy", "stays_policy")):
    v = np.asarray(per_episode[col])[succ] if col in per_episode else np.zeros(0)
    stays[key] = float(np.mean(v > 0)) if v.size else None
    stays[key + "_ci95"] = wilson_interval(int(np.sum(v > 0)), int(v.size)) if v.size else None
  return {
      "episodes": n,
      "successes": k,
      "success_rate": k / n if n else 0.0,
      "success_ci95": wilson_interval(k, n),
      # The paper's rule on the same episodes: delta_align crossed the final target, not dropped.
      "paper_success_rate": paper / n if n else 0.0,
      "paper_success_ci95": wilson_interval(paper, n),
      **stays,
      "drop_rate": rate(DROPPED),
      "timeout_rate": rate(TIMEOUT),
      "unstable_rate": rate(UNSTABLE),
      "avg_steps": float(lengths[succ].mean()) if k else None,
      "min_steps": int(lengths[succ].min()) if k else None,
      "max_steps": int(lengths[succ].max()) if k else None,
      "mean_return": float(np.mean(per_episode["ret"])) if n else 0.0,
      "mean_episode_length": float(lengths.mean()) if n else 0.0,
      "mean_final_align": float(np.mean(per_episode["final_align"])) if n else 0.0,
      "mean_max_align": float(np.mean(per_episode["max_align"])) if n else 0.0,
  }


def warm_start_chain(src: Optional[Dict[str, Any]], word: str = "warm-started") -> str:
  """", warm-started from A: N env steps on E[, itself warm-started from B: ...]" for a policy
  trained with train.py --init-from (each source's own warm start nested under init_from)."""
  if not src:
    return ""
  return (f", {word} from {src['checkpoint']}: {src.get('env_steps_trained') or 0:,} env steps on "
          f"{src.get('env_name')}" + warm_start_chain(src.get("init_from"), "itself warm-started"))


def format_table(res: Dict[str, Any]) -> str:
  """A readable table of one evaluation's result."""
  pct = lambda x: f"{100 * x:6.2f} %"
  lo, hi = res["success_ci95"]
  steps = ("n/a (no successes)" if res["avg_steps"] is None else
           f"avg {res['avg_steps']:.1f}   min {res['min_steps']}   max {res['max_steps']}")
  stays = lambda k: ("n/a (no successes, or not run)" if res.get(k) is None else
                     f"{pct(res[k])}   (95% CI {100 * res[k + '_ci95'][0]:.2f} - "
                     f"{100 * res[k + '_ci95'][1]:.2f} % of the successes)")
  # Results written before 0.2 counted the instantaneous rule and have none of its keys.
  rule = res.get("success_rule", f"delta_align > {res['align_target']:g} at one control step and "
                 "not dropped (the instantaneous rule of versions before 0.2)")
  held = []
  if "paper_success_rate" in res:
    plo, phi = res["paper_success_ci95"]
    held = [
        f"  paper's rule        {pct(res['paper_success_rate'])}   (95% CI {100 * plo:.2f} - "
        f"{100 * phi:.2f} %: delta_align > {res['align_target']:g} at one step, not dropped)",
        f"  stays flipped       {stays('stays_flipped_rate')}",
        f"    policy acting on  {stays('stays_flipped_rate_policy')}",
        f"    (E-up at rest {res.get('stays_steps')} steps after the success, hand held still / "
        "policy acting)"]
  trained = f"{res['env_steps_trained']:,}" if res.get("env_steps_trained") is not None else "?"
  lines = [
      f"{res['algo']} checkpoint {res['checkpoint']} (step {res['checkpoint_step']}, "
      f"{trained} env steps trained"
      + warm_start_chain(res.get("init_from")) + ")",
      f"env {res['env']}{''.join(' --env-set ' + kv for kv in res.get('env_set') or [])}: "
      f"{res['episodes']:,} episodes, {res['policy']} policy, seed {res['seed']}, time limit "
      f"{res['episode_length']} steps",
      f"success: {rule}",
      f"backend {res['backend']} on {res['device']}",
      "",
      f"  success rate        {pct(res['success_rate'])}   (95% CI {100 * lo:.2f} - {100 * hi:.2f} %, "
      f"{res['successes']:,}/{res['episodes']:,})",
      *held,
      f"  drop rate           {pct(res['drop_rate'])}",
      f"  timeout rate        {pct(res['timeout_rate'])}",
      f"  unstable rate       {pct(res['unstable_rate'])}",
      f"  steps to success    {steps}",
      f"  mean return         {res['mean_return']:8.2f}",
      f"  mean episode length {res['mean_episode_length']:8.1f} steps",
      f"  mean final / max delta_align  {res['mean_final_align']:.3f} / {res['mean_max_align']:.3f}",
      "",
      f"  wall {res['wall_s']:.1f} s (compile {res['compile_s']:.1f} s, rollout {res['rollout_s']:.1f} s, "
      f"{res['rounds']} {'chunk(s)' if res['backend'] == 'mjx' else 'batch(es)'} of "
      f"{res['num_envs']:,} envs)",
  ]
  if res.get("attention"):
    top = ", ".join(f"{k} {v:.3f}" for k, v in res["attention"]["top_keys"])
    lines.append(f"  attention: most attended dims {top}  -> {res['attention']['png']}")
  for k in ("video", "thumbnail"):
    if res.get(k):
      lines.append(f"  {k}: {res[k]}")
  return "\n".join(lines)


# --- the whole evaluation ----------------------------------------------------------------------
def _check_out_path(path, exts, what) -> Optional[pathlib.Path]:
  if path is None:
    return None
  p = pathlib.Path(path)
  if p.suffix.lower() not in exts:
    raise EvaluationError(f"{what} {p}: the file name must end in {' or '.join(exts)}")
  if p.exists() and p.is_dir():
    raise EvaluationError(f"{what} {p} is a folder")
  if not p.parent.exists():
    raise EvaluationError(f"{what} {p}: no such folder {p.parent}")
  reason = utils.unwritable(p.parent)
  if reason is not None:
    raise EvaluationError(f"{what} {p}: {reason}")
  return p


def evaluate(checkpoint_path, episodes: Optional[int] = None, seed: int = 0,
             deterministic: bool = True, num_envs: Optional[int] = None, backend: str = "mjx",
             video=None, video_episodes: int = 2, video_size=(480, 360), thumbnail=None,
             attention=None, matmul_precision: str = "highest", return_episodes: bool = False,
             stays_steps: int = runners.STAYS_STEPS,
             log: Optional[Callable[[str], None]] = None,
             on_result: Optional[Callable[[Dict[str, Any]], None]] = None) -> Dict[str, Any]:
  """Evaluates a checkpoint (a path, or a `Loaded` from `load` to reuse its compiled rollouts).

  Returns a JSON-able dict: success_rule (the env's, one line), hold_steps, success_rate (held
  success) and success_ci95 (Wilson), paper_success_rate (delta_align crossing alone),
  stays_flipped_rate (of the successes, the fraction E-up at rest after stays_steps more control
  steps with the hand held where it was; stays_steps 0 skips it: None) and
  stays_flipped_rate_policy (the same with the policy acting on), drop/timeout/unstable rates,
  avg/min steps of successful episodes, mean_return, episodes, algo, checkpoint step, env steps
  trained, backend, device, wall_s, ... With return_episodes, also "per_episode" lists
  (index, outcome, length, return, final_align) in episode order.
  matmul_precision: "highest" (default) runs the physics and the policy with full float32
  matrix products on every device; "default" leaves JAX's default, which on a GPU is TF32 and
  changes MJX's contact solutions enough to move success rates by many points (measured here:
  61.8% vs 50.4% on an H200 for one checkpoint, whose CPU figure is 50.4%).
  on_result: called with the result once every number is in it, before the optional media
  (video, thumbnail, attention map) are rendered and written: the CLI shows its table there, so
  that a media failure (rendering, a full disk) loses none of it.
  Every output path is checked up front (a folder that exists and takes a new file); each file
  is written whole or not at all (utils.atomic_write).
  Raises EvaluationError or one of ERRORS with a one-line message before the episodes run;
  utils.WriteError (or RenderError) for a media file that could not be written after them.
  """
  t_start = time.time()
  say = log or (lambda _: None)   # None: a library call, no notes and no progress bar
  if backend not in BACKENDS:
    raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
  if matmul_precision not in MATMUL_PRECISIONS:
    raise ValueError(f"unknown matmul precision {matmul_precision!r}; choose from "
                     f"{', '.join(MATMUL_PRECISIONS)}")
  n = DEFAULT_EPISODES[backend] if episodes is None else int(episodes)
  if n <= 0:
    raise ValueError(f"episodes must be positive, got {episodes}")
  if num_envs is not None and int(num_envs) <= 0:
    raise ValueError(f"num_envs must be positive, got {num_envs}")
  if int(stays_steps) < 0:
    raise ValueError(f"stays_steps must be >= 0, got {stays_steps}")
  if int(video_episodes) <= 0:
    raise ValueError(f"video_episodes must be positive, got {video_episodes}")
  video = _check_out_path(video, VIDEO_EXTS, "video")
  if video is not None:
    media.check_video_format(video)
  thumbnail = _check_out_path(thumbnail, (".png",), "thumbnail")
  attention = _check_out_path(attention, (".png", ".pdf", ".svg"), "attention")
  if thumbnail is not None and video is None:
    raise ValueError("a thumbnail is a frame strip of the video: pass video too")
  loaded = checkpoint_path if isinstance(checkpoint_path, Loaded) else load(checkpoint_path)
  if attention is not None and loaded.attention_fn() is None:
    raise EvaluationError(f"the {loaded.algo} policy has no attention (no MHSA layer): --attention "
                          f"needs an MHSA checkpoint (mhsa-ppo, mhsa-cl-ppo)")
  B = int(num_envs) if num_envs is not None else min(default_num_envs(backend), n)
  say(f"evaluating {loaded.algo} {loaded.step_dir} on {loaded.config.env_name}: {n:,} episodes, "
      f"{B:,} at once, {backend} on {jax.default_backend()}; success: {loaded.env.success_rule}")
  runner = runners.run_mjx if backend == "mjx" else runners.run_mujoco
  precision = None if matmul_precision == "default" else matmul_precision
  with jax.default_matmul_precision(precision):   # traced (and cached) per precision
    out = runner(loaded, n, int(seed), bool(deterministic), B, attention is not None, log,
                 stays_steps=int(stays_steps))
  if len(out["per_episode"]["outcome"]) != n:
    raise EvaluationError(f"internal: counted {len(out['per_episode']['outcome'])} episodes, not {n}")

  dev = jax.devices()[0]
  device = f"{dev.platform} ({dev.device_kind})"
  if backend == "mujoco":
    import mujoco  # pylint: disable=import-outside-toplevel
    device = f"cpu (MuJoCo {mujoco.__version__}; policy on {device})"
  res = summarize(out["per_episode"])
  gpu = jax.default_backend() == "gpu"
  if gpu and not DETERMINISTIC_GPU_OPS:
    say("note: --xla_gpu_deterministic_ops is not in force (JAX's backends started before "
        "mhsa_clppo.evaluate was imported): GPU results may differ slightly between runs of the "
        "same seed")
  res.update(algo=loaded.algo, checkpoint=str(loaded.step_dir), checkpoint_step=loaded.step,
             env_steps_trained=loaded.env_steps, env=str(loaded.config.env_name),
             episode_length=loaded.episode_length, align_target=loaded.env.final_target,
             success_rule=loaded.env.success_rule, hold_steps=loaded.env.hold_steps,
             stays_steps=int(stays_steps),
             start=start_region(loaded.env),
             seed=int(seed),
             policy="deterministic" if deterministic else "stochastic", backend=backend,
             device=device, matmul_precision=matmul_precision, num_envs=B, rounds=out["rounds"], compile_s=out["compile_s"],
             rollout_s=out["run_s"])
  # The physics the episodes ran on (a checkpoint's own training backend may differ).
  res["physics"] = "mujoco" if backend == "mujoco" else loaded.env.physics
  if gpu:   # CPU runs are bitwise reproducible either way
    res["deterministic_gpu_ops"] = DETERMINISTIC_GPU_OPS
  if loaded.init_from:   # trained in two stages (train.py --init-from): where the first one ran
    res["init_from"] = loaded.init_from
  picked = None
  if video is not None:
    picked = media.pick_episodes(out["records"], int(video_episodes), SUCCESS)
    res["video"] = str(video)
    res["video_episodes"] = [dict(index=r["index"], outcome=OUTCOME_NAMES[r["outcome"]],
                                  steps=r["length"]) for r in picked]
    if thumbnail is not None:
      res["thumbnail"] = str(thumbnail)
  if attention is not None:
    mean_heads = out["attn_sum"] / max(out["attn_n"], 1.0)         # [heads, n, n]
    mean = mean_heads.mean(axis=0)
    names = media.obs_names(loaded.env)
    received = mean.mean(axis=0)
    order = np.argsort(-received)
    title = (f"{loaded.algo} (step {loaded.step}): MHSA attention over {int(out['attn_n']):,} states "
             f"x {mean_heads.shape[0]} heads, {backend}, {res['policy']} policy")
    res["attention"] = dict(png=str(attention), states=int(out["attn_n"]), heads=int(mean_heads.shape[0]),
                            top_keys=[[names[i], float(received[i])] for i in order[:5]],
                            received={names[i]: float(received[i]) for i in range(len(names))})
  if loaded.env_set:   # "env" names the checkpoint's env; these made it another task
    res["env_set"] = list(loaded.env_set)
  res["wall_s"] = time.time() - t_start
  if return_episodes:
    pe = out["per_episode"]
    res["per_episode"] = dict(index=pe["idx"].tolist(), outcome=pe["outcome"].tolist(),
                              length=pe["length"].astype(int).tolist(), ret=pe["ret"].tolist(),
                              final_align=pe["final_align"].tolist(),
                              paper=pe["paper"].astype(int).tolist(),
                              **{k: pe[k].astype(int).tolist() for k in ("stays", "stays_policy")
                                 if k in pe})
  if on_result is not None:
    on_result(res)
  if attention is not None:
    with utils.atomic_write(attention) as tmp:
      media.plot_attention(mean, names, tmp, title)
  if video is not None:
    media.render_video(loaded.env.mj_model, picked, media.video_path(video, say), loaded.env.dt,
                       OUTCOME_NAMES, SUCCESS, size=tuple(video_size))(thumbnail)
  return res


# --- command line ------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
  p = utils.checkpoint_parser("python -m mhsa_clppo.evaluate", __doc__)
  p.add_argument("--episodes", type=int, default=None,
                 help="episodes to run (default 10,000 with mjx, 200 with mujoco)")
  p.add_argument("--seed", type=int, default=0, help="evaluation seed (start states, action noise)")
  p.add_argument("--json", nargs="?", const=True, default=None, metavar="OUT.json",
                 help="print the result as one JSON object, last line; with a file name, write it "
                      "there instead")
  p.add_argument("--stays-steps", type=int, default=runners.STAYS_STEPS,
                 help="control steps each success runs on to check it stays flipped (default "
                      f"{runners.STAYS_STEPS} = 1 s; 0 skips the check)")
  p.add_argument("--stochastic", action="store_true",
                 help="sample actions from the Gaussian policy (default: its mean)")
  p.add_argument("--num-envs", type=int, default=None,
                 help="episodes at once (default: 1,000 on CPU / 10,000 on GPU with mjx; 50 with mujoco)")
  p.add_argument("--backend", default="mjx", help="mjx (default: batched on the device) or mujoco "
                 "(plain MuJoCo on the CPU, a cross-check; slow)")
  p.add_argument("--video", default=None, metavar="OUT.gif|OUT.mp4",
                 help="render a few episodes (overview camera) to a GIF or mp4")
  p.add_argument("--video-episodes", type=int, default=2,
                 help="episodes in the video (default 2: the first success and the first failure)")
  p.add_argument("--video-size", type=int, nargs=2, default=(480, 360), metavar=("W", "H"))
  p.add_argument("--thumbnail", default=None, metavar="OUT.png",
                 help="with --video: start/middle/end frames of the first successful video "
                      "episode, e.g. docs/eval_thumbnail.png")
  p.add_argument("--matmul-precision", default="highest",
                 help="highest (default: full float32 products, as on a CPU) or default (JAX's own: "
                      "TF32 on GPUs, which shifts MJX's physics and the success rate)")
  p.add_argument("--attention", default=None, metavar="OUT.png",
                 help="mean MHSA attention over the evaluated states (MHSA policies only)")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="evaluate in an env whose config differs from the checkpoint's by a dotted "
                      "key, as in train.py, e.g. --env-set init.cube_yaw_gap=0 (repeatable)")
  return p


def main(argv=None) -> int:
  try:
    args = build_parser().parse_args(argv)
  except utils.ArgError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  shown = []   # set once the table is out: a failure after it is no bad input
  try:
    if args.backend not in BACKENDS:
      raise ValueError(f"unknown --backend {args.backend!r}; choose from {', '.join(BACKENDS)}")
    if args.matmul_precision not in MATMUL_PRECISIONS:
      raise ValueError(f"unknown --matmul-precision {args.matmul_precision!r}; choose from "
                       f"{', '.join(MATMUL_PRECISIONS)}")
    if args.stays_steps < 0:
      raise ValueError(f"--stays-steps must be >= 0, got {args.stays_steps}")
    for name in ("episodes", "num_envs", "video_episodes"):
      v = getattr(args, name)
      if v is not None and v <= 0:
        raise ValueError(f"--{name.replace('_', '-')} must be positive, got {v}")
    if min(args.video_size) <= 0:
      raise ValueError(f"--video-size must be positive, got {args.video_size}")
    utils.quiet_logs()
    utils.enable_compile_cache()
    if args.backend == "mujoco" and args.episodes is None:
      print(f"note: --backend mujoco steps plain MuJoCo in a Python loop; running "
            f"{DEFAULT_EPISODES['mujoco']} episodes (pass --episodes for more)", file=sys.stderr)
    json_path = (None if args.json in (None, True) else
                 _check_out_path(args.json, (".json",), "--json"))
    log = lambda s: print(s, file=sys.stderr, flush=True)
    target = (loading.load_with_env_set(args.checkpoint, args.env_set) if args.env_set
              else args.checkpoint)

    def show(res):
      """The table and the JSON, before any media file is rendered or written."""
      print(format_table(res), flush=True)
      if json_path is not None:
        utils.write_text(json_path, json.dumps(res) + "\n")
      elif args.json:
        print(json.dumps(res), flush=True)
      shown.append(True)

    evaluate(target, episodes=args.episodes, seed=args.seed,
             deterministic=not args.stochastic, num_envs=args.num_envs, backend=args.backend,
             video=args.video, video_episodes=args.video_episodes,
             video_size=tuple(args.video_size), thumbnail=args.thumbnail,
             attention=args.attention, matmul_precision=args.matmul_precision,
             stays_steps=args.stays_steps, log=log, on_result=show)
  except utils.WriteError as e:
    print(f"error: {e}", file=sys.stderr)
    return utils.EX_IOERR
  except Exception as e:  # pylint: disable=broad-except
    if not shown and not isinstance(e, (EvaluationError,) + ERRORS):
      raise
    print(f"error: {utils.first_line(e)}", file=sys.stderr)
    return 1 if shown else 2   # after the table: a media file failed to render
  return 0


def _drop_event_loop_noise() -> None:
  """After a failed restore orbax's background tasks print "Event loop is closed" tracebacks
  (as unraisable exceptions), which would break the one-line error on stderr; the command line
  drops exactly those."""
  default_hook = sys.unraisablehook

  def hook(unraisable):
    if isinstance(unraisable.exc_value, RuntimeError) and "Event loop is closed" in str(unraisable.exc_value):
      return
    default_hook(unraisable)
  sys.unraisablehook = hook


if __name__ == "__main__":
  _drop_event_loop_noise()
  sys.exit(main())
