site_name: fscbf
site_description: Feasible-space control barrier functions in JAX
repo_url: https://github.com/fscbf/fscbf
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Getting started: index.md
  - Concepts: concepts.md
  - Examples: examples.md
  - Case studies: studies.md
  - ROS 2 node: ros2.md
  - Performance: performance.md
  - API reference:
      - api/index.md
      - fscbf: api/fscbf.md
      - fscbf.geometry: api/geometry.md
      - fscbf.barriers: api/barriers.md
      - fscbf.dynamics: api/dynamics.md
      - fscbf.nominal: api/nominal.md
      - fscbf.sim: api/sim.md
      - fscbf.humans: api/humans.md
      - fscbf.navigation: api/navigation.md
      - fscbf.reachability: api/reachability.md
      - fscbf.ros2: api/ros2.md
      - fscbf.studies: api/studies.md
      - fscbf.schema: api/schema.md
markdown_extensions:
  - admonition
  - tables
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null
            show_source: false
            members_order: source
            show_root_heading: true
            filters: ["!^_"]
