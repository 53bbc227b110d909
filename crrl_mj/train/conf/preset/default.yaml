# @package _global_
# Default scale: about 20 minutes on a 2-core CPU (README, "Benchmarks and measured results").
episodes: 100
collect_episodes: 6
worlds: 2
