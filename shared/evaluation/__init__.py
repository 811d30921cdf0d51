"""Simulated grasp evaluation (thesis 3.3.3): episodes in PyBullet, their scores and MCAP
recordings, and Bayesian tuning of the policy on recorded scenes."""
