"""Learning-curve figures (matplotlib, headless)."""

from __future__ import annotations

import json
import pathlib
from typing import Dict, List, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def read_jsonl(path: str | pathlib.Path) -> List[Dict]:
  rows = []
  for line in pathlib.Path(path).read_text().splitlines():
    if line.strip():
      rows.append(json.loads(line))
  return rows


def learning_curve(rows: Sequence[Dict], out_png: str | pathlib.Path, title: str = "") -> None:
  """Average episode reward and success rates against env steps, like the paper's figure."""
  steps = np.array([r["env_steps"] for r in rows])
  fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
  ax1.plot(steps, [r["episode_reward"] for r in rows], color="tab:blue")
  ax1.set_xlabel("env steps")
  ax1.set_ylabel("average episode reward")
  ax1.grid(alpha=0.3)
  ax2.plot(steps, [r["success_rate"] for r in rows], label="success (current target)")
  ax2.plot(steps, [r["final_success_rate"] for r in rows], label="success (final criterion)")
  if rows and "dropped_rate" in rows[0]:
    ax2.plot(steps, [r["dropped_rate"] for r in rows], label="drop", alpha=0.7)
  ax2.plot(steps, [r["align_target"] for r in rows], "k--", label="curriculum target", alpha=0.6)
  ax2.set_ylim(-0.02, 1.02)
  ax2.set_xlabel("env steps")
  ax2.set_ylabel("rate")
  ax2.grid(alpha=0.3)
  ax2.legend(fontsize=8, loc="lower right")
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(out_png, dpi=110)
  plt.close(fig)
