site_name: vep-torchrl
site_description: Value Explicit Pretraining (VEP) for PyTorch and TorchRL
docs_dir: docs
site_dir: site
strict: true

# pages kept beside the results they describe, linked from the guides
not_in_nav: |
  /results/**
# the docs build's own griffe extension is not a page
exclude_docs: |
  /_ext/

# docs-serve also reloads when a docstring changes
watch:
  - src

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              # "Args: a, b, c: ..." documents several parameters in one entry
              warn_unknown_params: false
              warn_missing_types: false
            extensions:
              - docs/_ext/sphinx_roles.py:SphinxRoles
            show_source: false

nav:
  - Home: index.md
  - Installation: installation.md
  - Concepts: concepts.md
  - Design: design.md
  - Reference facts: reference.md
  - User guide:
      - Datasets: datasets.md
      - Samplers: samplers.md
      - Pretraining: pretraining.md
      - Training: training.md
      - Composing with your own TorchRL code: composing.md
      - Evaluation: evaluation.md
      - Experiments: experiments.md
      - Devices, mixed precision and trackers: devices.md
      - Running at scale: running_at_scale.md
      - Safety: safety.md
      - Extending (plugins): extending.md
  - Benchmarks:
      - City navigation: navigation.md
      - Ant maze: ant_maze.md
      - The Atari study: study_atari.md
      - The navigation and ant-maze study: study_nav_ant.md
      - The transfer study: study_transfer.md
  - API reference:
      - api/index.md
      - vep_torchrl.data: api/data.md
      - vep_torchrl.samplers: api/samplers.md
      - vep_torchrl.losses: api/losses.md
      - vep_torchrl.models: api/models.md
      - vep_torchrl.transforms: api/transforms.md
      - vep_torchrl.pretrain: api/pretrain.md
      - vep_torchrl.rl: api/rl.md
      - vep_torchrl.envs: api/envs.md
      - vep_torchrl.collect: api/collect.md
      - vep_torchrl.suite: api/suite.md
      - vep_torchrl.experiment: api/experiment.md
      - vep_torchrl.jobs: api/jobs.md
      - vep_torchrl.diagnostics: api/diagnostics.md
      - vep_torchrl.errors: api/errors.md
