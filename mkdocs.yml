site_name: kitejax
site_description: Differentiable simulation and identification of parachute systems in JAX
repo_name: kitejax
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/brightness-4
        name: Light mode

exclude_docs: |
  gen_cli.py
  _hooks/

hooks:
  - docs/gen_cli.py

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
      toc_depth: 3
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      check_paths: true

extra_javascript:
  - _static/mathjax-config.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            heading_level: 2
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            scoped_crossrefs: true
            relative_crossrefs: true
            filters: ["!^_"]
            show_submodules: false
            show_if_no_docstring: true
            inherited_members: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Planar parachute-load (1964): guides/planar.md
      - 6-DOF canopy with payload: guides/canopy.md
      - Tethered bodies and the wind kite: guides/tethered.md
      - Ground-tethered kite: guides/ground-kite.md
      - Point-mass descent: guides/descent.md
      - Descent checks and honest spreads: guides/descent-checks.md
      - Simulating: guides/simulate.md
      - Fast ensembles and gradients: guides/ensembles.md
      - Designing a drop test: guides/design.md
  - Flight logs:
      - Logs and channel maps: logs/index.md
      - Load-time checks: logs/checks.md
  - Fitting:
      - Fitting a record: fitting/index.md
      - Model adequacy: fitting/adequacy.md
  - Monte Carlo and sensitivity: studies.md
  - Command line:
      - Commands: cli/index.md
      - Exit codes: cli/exit-codes.md
      - Outputs, figures, HTML report and Ctrl-C: cli/outputs.md
  - File formats:
      - System files: reference/system-files.md
      - Channel maps: reference/channel-map.md
      - Sensor files: reference/sensors.md
      - Fit and study tables: reference/fit-and-studies.md
  - The model:
      - Overview: model/index.md
      - Frames and attitude: model/frames.md
      - Kirchhoff's equations: model/kirchhoff.md
      - Aerodynamics: model/aerodynamics.md
      - Atmosphere and wind: model/atmosphere.md
      - Tethers: model/tethers.md
      - Multi-body assembly: model/multibody.md
      - Inertia conventions: model/inertia-convention.md
      - Point-mass descent: model/descent.md
      - Planar system (1964): model/planar.md
      - Measurements: model/measurements.md
      - Estimator: model/estimator.md
  - Benchmarks: benchmarks.md
  - References: references.md
  - Development:
      - Tests and their groups: development/testing.md
      - Mutation testing: development/mutation.md
  - API reference:
      - Top level: api/core.md
      - Physics: api/physics.md
      - Systems: api/systems.md
      - Analysis: api/analysis.md
      - Configuration files: api/config.md
      - Flight logs: api/logs.md
      - Identification: api/identify.md
