# python -m crrl_mj.train task=tjunction  (see `python -m crrl_mj.train --help`)
# Multirun: python -m crrl_mj.train -m task=straight,tjunction seed=0,1 [hydra/launcher=joblib]
# (crrl_mj.sweep); the paper's grid: python -m crrl_mj.train -m grid=paper.
defaults:
  - train_schema
  - task: tjunction
  - preset: default
  - grid: none
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

# Hydra stays out of the working directory: no chdir, no outputs/, no .hydra/, no log files.
# A multirun's jobs write their run folders to <out>/<task>/seed_<seed> as a single run does;
# the sweep folder holds Hydra's multirun.yaml, one <job number>/job.json per job and
# sweep_summary.md (crrl_mj.sweep.SweepSummary).
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
  sweep:
    dir: ${out}/multirun/${now:%Y-%m-%d_%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  callbacks:
    sweep_summary:
      _target_: crrl_mj.sweep.SweepSummary
