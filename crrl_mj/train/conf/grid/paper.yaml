# @package _global_
# The paper's experiment grid: every scenario x 5 training seeds at the paper's scale
# (2,000 causal-training episodes each). python -m crrl_mj.train -m grid=paper
# Command-line values win: -m grid=paper seed=0,1 preset=smoke is a quick look at the grid.
hydra:
  sweeper:
    params:
      task: straight,roundabout,tjunction
      seed: 0,1,2,3,4
      preset: paper
