site_name: ehss_jax
site_description: JAX batch simulator for the robust control of electro-hydraulic servo systems
docs_dir: docs
site_dir: build/site
exclude_docs: |
  scripts/
  results/tables/
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Scenarios: guide/scenarios.md
      - ehss simulate: guide/simulate.md
      - ehss show and ehss list: guide/show.md
      - ehss sweep: guide/sweep.md
      - ehss tune: guide/tune.md
      - ehss bench: guide/bench.md
      - ehss claims: guide/claims.md
      - Hardware in the loop: guide/hardware.md
      - Output feedback and adaptation: guide/output-feedback.md
      - Bad input, refused: guide/input-checks.md
      - Python API: guide/python-api.md
      - Recipes: recipes.md
  - Reference:
      - The --set keys: reference/keys.md
      - Configuration files: reference/configs.md
      - API: reference/api.md
  - Methods and validation:
      - The model and its errata: methods/model.md
      - Numerics and convergence: methods/numerics.md
      - Cross-checks: methods/cross-checks.md
      - Tuning methods and their cost: methods/tuning.md
      - The bench's statistics: methods/bench-statistics.md
  - Results:
      - SMC against backstepping: results/benchmark.md
      - On real hardware: results/hardware.md
      - Fronts under a chattering limit: results/fronts.md
      - Tuning methods at equal cost: results/tuning-methods.md
      - Tuning a new problem: results/tune-suite.md
      - The thesis's claims: results/claims.md
      - Performance: results/performance.md
  - Known limitations: limitations.md
  - Changelog: changelog.md
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            show_submodules: false
            filters: ["!^_"]
            heading_level: 3
