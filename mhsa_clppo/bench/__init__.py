"""Speed benchmarks of the env and the trainers (the CLIs are in benchmarks/).

measure: one measurement of a spec (env only, our trainer, Brax's PPO, the SGD phase) and the
device it ran on. plan: the ordered list of specs and how they run (in this process or one
process each, compiled ahead in parallel, within a time budget). startup: `python train.py` to
its first update line. report: the summary, ratios against the targets (targets.TARGETS), the
markdown tables and the JSON file. mhsa_layer, profile_sgd and plot_scaling: the MHSA actor's
pieces timed alone, the SGD phase's profiler trace, and the scaling plot of result files.
"""
