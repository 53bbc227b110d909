# @package _global_
# Default scale: about 20 minutes on a 2-core CPU (README, "Benchmarks and measured results").
episodes: 100
collect_episodes: 18  # held-out Brier skill 0.14 at 6 episodes, 0.34 at 18 (docs/causal.md)
worlds: 2
