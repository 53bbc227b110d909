# @package _global_
# Default scale: finishes in about 30 minutes on a 2-core CPU (see README, "Measured").
episodes: 60
collect_episodes: 6
worlds: 2
