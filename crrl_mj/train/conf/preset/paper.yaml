# @package _global_
# The paper's schedule: 2,000 causal-training episodes of 500 steps.
episodes: 2000
collect_episodes: 40
worlds: 2
# Monte Carlo returns, as the paper trains (GAE lambda 1).
gae_lambda: 1.0
