site_name: sb3-sigma
site_description: >-
  Independent DQN learners for Dec-POMDPs conditioned on the plan-time sufficient statistic
  (i-DQN, sigma-DQN, sigma-delta-DQN), on Stable-Baselines3.
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - toc.follow

hooks:
  - docs/hooks.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Training: training.md
      - Problems and .dpomdp files: problems.md
      - Many seeds at once: seeds.md
      - Presets and tuning: presets.md
      - Sweeps, reports and clusters: sweeps.md
  - How it works: how-it-works.md
  - Results: results.md
  - Performance: performance.md
  - API reference:
      - sb3_sigma.core: reference/core.md
      - sb3_sigma.learning: reference/learning.md
      - wrappers: reference/wrappers.md
  - Changelog: changelog.md

exclude_docs: |
  hooks.py
