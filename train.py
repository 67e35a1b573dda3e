#!/usr/bin/env python
"""Train PPO / MHSA-PPO / CL-PPO / MHSA-CL-PPO (or the DDPG baseline) on the hand-cube flip.

The command line of mhsa_clppo.training.cli (`python train.py --help`; installed, also
`mhsa-clppo-train`).
"""

import sys

from mhsa_clppo.training.cli import main

if __name__ == "__main__":
  sys.exit(main())
