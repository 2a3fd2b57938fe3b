site_name: fscbf
site_description: Feasible-space control barrier functions in JAX
repo_url: https://github.com/fscbf/fscbf
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  # the system's fonts, not Google Fonts': the site loads nothing from another host
  # (tools/docs_site.py check fails on an asset from one)
  font: false
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Getting started: index.md
  - Tutorial: tutorial.ipynb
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
      - fscbf.mpc: api/mpc.md
      - fscbf.sim: api/sim.md
      - fscbf.tune: api/tune.md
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
# MathJax's configuration, then MathJax itself: a pinned copy that `make docs` vendors
# from the npm registry (git-ignored; for `mkdocs serve`, first run
# `python tools/docs_site.py fetch-mathjax docs/javascripts/vendor/mathjax`)
extra_javascript:
  - javascripts/mathjax.js
  - javascripts/vendor/mathjax/es5/tex-mml-chtml.js
plugins:
  - search
  # the notebook tutorial, executed at every build: a cell that raises fails the build
  - mkdocs-jupyter:
      include: ["*.ipynb"]  # not the .py and (jupytext) .md files it also takes by default
      execute: true
      allow_errors: false
      # the interpreter that runs mkdocs (.venv's), whatever kernel the notebook names
      kernel_name: python3
      cache: false  # keyed on the notebook alone: it would hide a change to fscbf
      include_requirejs: false
      # its template always writes a MathJax 2 <script src> (a CDN's by default): an empty
      # script instead; the site's MathJax 3 typesets the notebook (javascripts/mathjax.js)
      custom_mathjax_url: "data:text/javascript,"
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
