# @package _global_
# No sweep grid: a multirun sweeps what the command line lists (task=a,b seed=0,1).
