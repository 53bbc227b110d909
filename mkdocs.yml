site_name: crrl_mj
site_description: Causal-guided PPO with rule-based recovery on MuJoCo and dm-control
docs_dir: docs
site_dir: site
strict: true
# Raw evaluation run folders copied into the results: their plots are not kept in the repository.
exclude_docs: |
  results/paper/evaluation/
# Every broken link or anchor fails the strict build; pages under results/ are reached by links,
# not the nav.
validation:
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
theme:
  name: mkdocs
nav:
  - Home: index.md
  - Environments: environments.md
  - Observation and channel contract: CONTRACTS.md
  - Training and configuration: training.md
  - Recovery rules: recovery.md
  - Causal model: causal.md
  - Perception: perception.md
  - Evaluation: evaluation.md
  - Telemetry and Foxglove: telemetry.md
  - Cluster use: cluster.md
  - Performance: performance.md
  - Reliability: reliability.md
  - Architecture: architecture.md
  - API reference:
      - crrl_mj.envs: api/envs.md
      - crrl_mj.causal: api/causal.md
      - crrl_mj.train: api/train.md
      - crrl_mj.eval: api/eval.md
      - crrl_mj.telemetry: api/telemetry.md
      - crrl_mj.perception: api/perception.md
      - crrl_mj.assets: api/assets.md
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
