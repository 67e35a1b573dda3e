"""MHSA-CL-PPO: PPO with multi-head self-attention and curriculum learning, on MJX."""

__version__ = "0.1.0"
