site_name: sbhl-jax
site_description: A JAX simulator of a collagen fibril sliding on polymers with sacrificial bonds and hidden length (Wang & Elbanna)
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    scheme: default
    primary: blue grey

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # argument types are in the signatures (or the prose: units and shapes)
            docstring_options:
              warn_missing_types: false
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_bases: false
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            members_order: source
            heading_level: 3
            filters: ["!^_"]

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Polymer pulls and bundles: guides/pulls.md
      - Chain runs and ensembles: guides/chain.md
      - Dask clusters and several hosts: guides/dask.md
      - Fibril breakage and dynamics: guides/breakage.md
      - The paper's parametric studies: parametric.md
      - AFM data: afm.md
      - Fitting AFM curves: fitting.md
      - Command line, run files, run folders, checkpoints: guides/cli.md
      - Notebooks: guides/notebooks.md
  - The model:
      - Overview: model/index.md
      - Polymer force law, populations, kinetics: model/polymer.md
      - Adaptive event stepping: model/stepping.md
      - Fibril spring law: model/fibril.md
      - Chain and quasistatic solver: model/chain.md
      - Dynamic solver and switching: model/dynamic.md
      - Outcomes and batches: model/outcomes.md
      - Crack metrics: model/metrics.md
      - How the crack grows: model/crack_growth.md
      - The paper's timing: model/timing.md
      - Runs on disk: model/runs.md
      - AFM curves and fitting: model/afm.md
      - Derivatives: model/derivatives.md
  - API reference:
      - Polymer: api/polymer.md
      - Chain: api/chain.md
      - Runs: api/runs.md
      - Study and metrics: api/study.md
      - AFM: api/afm.md
      - Command line: api/cli.md
  - Benchmarks: benchmarks.md
  - Changelog: changelog.md
