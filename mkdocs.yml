site_name: jaxmb
site_description: Exact, batched, differentiable multibody kinematics and dynamics from one constraint function, in JAX.
docs_dir: docs
exclude_docs: |
  _ext/

site_dir: site
repo_url: ""

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    scheme: default

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/_ext/runtime_docstrings.py:RuntimeDocstrings
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            heading_level: 2

nav:
  - Getting started: index.md
  - User's guide:
      - The course assignment: seed.md
      - Conventions: conventions.md
      - Constraint terms: constraints.md
      - Position analysis: position.md
      - Batches, chunks and devices: batches.md
      - Kinematic analysis: kinematics.md
      - Mechanisms: mechanisms.md
      - Dynamics: dynamics.md
      - The command line: cli.md
      - Performance: performance.md
      - IFToMM benchmarks: iftomm.md
  - Contributing:
      - Design: design.md
      - Internals: internals.md
      - Development: development.md
      - Changelog: changelog.md
  - API reference:
      - Constraints: api/constraints.md
      - Position analysis: api/position.md
      - Kinematic analysis: api/kinematics.md
      - Dynamics: api/dynamics.md
      - jaxmb.rotations: api/rotations.md
      - jaxmb.mechanisms: api/mechanisms.md
      - jaxmb.models: api/models.md
      - jaxmb.solvers: api/solvers.md
      - Compilation cache: api/compilation.md
