# python -m crrl_mj.train task=tjunction  (see `python -m crrl_mj.train --help`)
defaults:
  - train_schema
  - task: tjunction
  - preset: default
  - _self_
