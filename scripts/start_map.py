#!/usr/bin/env python
"""Where does a policy succeed? Its start region coloured by outcome, and a filmstrip of a flip.

  python scripts/start_map.py --checkpoint runs/x --episodes 2000 \\
      --out docs/task_start_map.png --strip docs/task_flip_strip.png --json results/task/start_map.json

Evaluates the checkpoint (MJX, deterministic, `python -m mhsa_clppo.evaluate`'s episodes: episode
i starts from the env's reset of its own key), recovers each start's cube x, y and yaw from that
same reset, and plots them coloured by success / drop / time-out. With --strip, the successful
episode of largest start |yaw| is replayed through the MJX env and 6 frames of it are rendered
(needs an offscreen OpenGL: EGL or OSMesa, picked by the package; MUJOCO_GL overrides).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from mhsa_clppo import evaluate as ev, media
from mhsa_clppo.experiments import start_map

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True)
  p.add_argument("--episodes", type=int, default=2000)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default=str(ROOT / "docs" / "task_start_map.png"))
  p.add_argument("--strip", default=None,
                 help="PNG filmstrip of the successful episode from the hardest start (largest |yaw|)")
  p.add_argument("--json", default=None, help="per-episode starts and outcomes (small JSON)")
  p.add_argument("--camera", default="overview", help="camera of the filmstrip (the XML's)")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="an env whose config differs from the checkpoint's by a dotted key, as in "
                      "train.py (repeatable)")
  args = p.parse_args(argv)
  if args.episodes <= 0:
    print("error: --episodes must be positive", file=sys.stderr)
    return 2
  try:
    loaded = ev.loading.load_with_env_set(args.checkpoint, args.env_set)
    smap = start_map.measure(loaded, args.episodes, args.seed)
  except ev.ERRORS + (ev.EvaluationError,) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  start_map.plot(loaded, smap, args.out)
  print(f"wrote {args.out}: {smap['eval']['successes']} successes of {smap['eval']['episodes']}")
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(start_map.record(loaded, smap, args.seed)))
  if args.strip:
    try:
      filmed = start_map.film(loaded, smap, args.camera)
    except media.RenderError as e:
      print(f"error: {e}", file=sys.stderr)
      return 2
    if filmed is None:
      print("no successful episode to film", file=sys.stderr)
      return 0
    strip, said = filmed
    strip.save(args.strip)
    print(f"wrote {args.strip}: {said}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
