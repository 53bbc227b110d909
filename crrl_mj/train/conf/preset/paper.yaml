# @package _global_
# The paper's schedule: 2,000 causal-training episodes of 500 steps.
episodes: 2000
collect_episodes: 40
worlds: 2
