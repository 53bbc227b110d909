# python -m crrl_mj.eval: the schema (crrl_mj.eval.config.EvalConfig) is registered in Hydra's
# ConfigStore as "eval_schema"; this file only selects it and keeps Hydra from touching the
# working directory: no chdir, no outputs/ folder, no .hydra/ subfolder, no log files.
defaults:
  - eval_schema
  - override hydra/help: crrl_eval_help
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
  # -m / --multirun (crrl_mj.sweep): each job's run folder is its job folder
  # <out>/multirun/<date_time>/<job number>, next to job.json; sweep_summary.md at the end.
  sweep:
    dir: ${out}/multirun/${now:%Y-%m-%d_%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  callbacks:
    sweep_summary:
      _target_: crrl_mj.sweep.SweepSummary
