"""Experiments users run on the task and on trained policies, one module each: the paper's grid
(grid.py) and its report (report.py, docs/results.md), the one-factor robustness table
(robustness.py), the no-learning baselines (baselines.py), checks of the simulation (checks.py),
the start map (start_map.py), the task report (task_report.py, docs/task_results.md) and where
a policy's time-outs end (timeouts.py).

The command-line wrappers live in scripts/; the logic, and what tests import, lives here.
"""
