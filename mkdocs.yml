site_name: crrl_mj
site_description: Causal-guided PPO with rule-based recovery on MuJoCo and dm-control
docs_dir: docs
site_dir: site
strict: true
# Raw evaluation run folders copied into the results: their plots are not kept in the repository.
exclude_docs: |
  results/paper/evaluation/
theme:
  name: mkdocs
nav:
  - Home: index.md
  - API reference:
      - crrl_mj.envs: api/envs.md
      - crrl_mj.causal: api/causal.md
      - crrl_mj.train: api/train.md
      - crrl_mj.eval: api/eval.md
      - crrl_mj.telemetry: api/telemetry.md
      - crrl_mj.perception: api/perception.md
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # Several docstrings document grouped parameters ("width, height: ...") under Args.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_submodules: true
            show_source: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
