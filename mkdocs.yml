# The documentation site: `mkdocs serve` (live preview) or `mkdocs build --strict` (into site/).
# mkdocs-material + mkdocstrings-python + mkdocs-jupyter, as diffrax, equinox and optax do:
# Markdown pages beside the code, the API from the docstrings, the notebooks rendered unexecuted.
# tests/test_docs.py builds it strictly (a warning fails) and runs every ```python block.
site_name: jaxcdpr
site_description: State estimation of cable-driven parallel robots in JAX
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # the docstrings name grouped arguments (`q, qd: ...`) and leave types to the
            # signatures: not warnings here
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
              returns_multiple_items: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true
  - mkdocs-jupyter:
      execute: false
      include_source: true
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
# Add a page: put docs/<topic>.md beside the others and one line under its section here
# (a page missing from the nav fails the strict build, see `validation` below).
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tasks:
      - Your robot and its log: your-robot.md
      - Real robots, real logs: real-logs.md
      - More sensors: sensors.md
      - The accelerometer as the motion model: inertial.md
      - Smoothing a log: smoothing.md
      - Payload, force and friction: friction.md
      - Identifying the robot: identification.md
      - Sensitivity sweeps: sweeps.md
      - Tuning by gradient: tuning.md
      - Plotting an estimate: plotting.md
      - The library in a JAX pipeline: jax-pipeline.md
  - Rigid platforms:
      - Planning and simulation: rigid-platforms.md
      - The rigid-platform model: rigid_model.md
      - Observers on a rigid platform: rigid-observers.md
  - Reference:
      - The command line: cli.md
      - File formats: file-formats.md
      - The model: model.md
      - Performance: benchmarks.md
      - What bounds the batched rate: performance.md
      - The paper's reproduction: paper.md
  - Notebooks:
      - The paper's reproduction: notebooks/01_paper_reproduction.ipynb
      - The sensitivity sweep: notebooks/02_sensitivity_sweep.ipynb
      - Tuning by gradient: notebooks/03_autotuning.ipynb
      - Your robot: notebooks/04_your_robot.ipynb
  - API reference:
      - The curated API: api/index.md
      - Submodules: api/submodules.md
  - Development: development.md
