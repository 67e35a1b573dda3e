"""Trainers: on-device PPO variants (ppo.py) and a DDPG baseline, with Brax-style modules."""
