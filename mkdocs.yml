site_name: sdec-trl
site_description: Spectral Dynamics Embedding Control (SDEC) for stochastic nonlinear systems, as a TorchRL pipeline
docs_dir: docs
exclude_docs: |
  _griffe/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Defining your own system: custom-system.md
  - The four systems: systems.md
  - Algorithms: algorithms.md
  - Results: results.md
  - API reference:
      - sdec_trl: reference/sdec_trl.md
      - sdec_trl.envs: reference/envs.md
      - sdec_trl.transforms: reference/transforms.md
      - sdec_trl.modules: reference/modules.md
      - sdec_trl.losses: reference/losses.md
      - sdec_trl.baselines: reference/baselines.md
      - sdec_trl.training: reference/training.md
      - sdec_trl.benchmark: reference/benchmark.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      # custom-system.md includes examples/custom_system.py; a missing file fails the build
      base_path: !relative $config_dir
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              # the reST roles, math and tables inside the docstrings, as Markdown
              - docs/_griffe/rst_docstrings.py:RstDocstrings
            docstring_style: google
            docstring_options:
              # the docstrings document related parameters together ("resume, overwrite,
              # progress: ...") and leave **kwargs untyped: not errors
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            members_order: source
            separate_signature: true
            show_root_heading: true
            merge_init_into_class: true
