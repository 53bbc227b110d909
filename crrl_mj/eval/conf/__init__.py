"""Hydra config module of ``python -m crrl_mj.eval`` (``config.yaml``)."""
