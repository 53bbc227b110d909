# @package _global_
# A seconds-long end-to-end run (tests, first look): tiny worlds, short episodes.
episodes: 2
collect_episodes: 2
collect_interventions: 1
worlds: 1
max_steps: 60
npcs: 2
pedestrians: 1
fit_refine: false
mini_batches: 1
vectorization: sync
