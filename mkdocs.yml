site_name: jaxvrp
site_description: Multi-vehicle routing with time windows under restricted observability, in JAX.
site_url: https://jaxvrp.github.io/jaxvrp/
repo_url: https://github.com/jaxvrp/jaxvrp
repo_name: jaxvrp/jaxvrp
edit_uri: ""
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - scripts/mkdocs_hooks.py
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
validation:
  links:
    not_found: warn
    absolute_links: warn
    unrecognized_links: warn
  anchors: warn
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The environment: environment.md
  - The policy: policy.md
  - Training: training.md
  - Evaluation: evaluation.md
  - Your own instance files: instance-files.md
  - Scale-out and GPUs: scale-out.md
  - Design decisions: design.md
  - Results: benchmarks/RESULTS.md
  - Benchmarks: benchmarks/README.md
  - Development: development.md
  - API reference:
      - jaxvrp: api/index.md
      - jaxvrp.env: api/env.md
      - jaxvrp.policy: api/policy.md
      - jaxvrp.train: api/train.md
      - jaxvrp.eval: api/eval.md
      - jaxvrp.parallel: api/parallel.md
      - jaxvrp.jumanji_env: api/jumanji_env.md
