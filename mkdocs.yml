site_name: reachjax
site_description: Hamilton-Jacobi reachability with neural value functions in JAX, certified by scenario optimisation and conformal prediction.
docs_dir: docs
site_dir: site
strict: true
# every kind of broken link is a warning, so that strict mode fails the build on it
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Quickstart notebook: quickstart.ipynb
  - A new system: new_system.md
  - Command line: cli.md
  - Library map: library.md
  - Method: method.md
  - Results: results.md
  - Replication (pre-registered): replication.md
  - Disturbed systems (Air3D): air3d.md
  - Development history: history.md
  - Counterexamples and grid checks: falsification.md
  - Reliability: reliability.md
  - Deploy a safety filter: deploy.md
  - Scale: scale.md
  - results.json schema: results-schema.md
  - API:
      - Overview: api/index.md
      - reachjax.systems: api/systems.md
      - reachjax.value: api/value.md
      - reachjax.simulate: api/simulate.md
      - reachjax.certificates: api/certificates.md
      - reachjax.verification: api/verification.md
      - reachjax.training: api/training.md
      - reachjax.grid: api/grid.md
      - reachjax.search: api/search.md
      - reachjax.deploy: api/deploy.md
      - reachjax.study: api/study.md
      - reachjax.modes, zoo, types: api/top_level.md
      - reachjax.plotting: api/plotting.md
      - reachjax.util: api/util.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.arithmatex:
      generic: true

plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: public
            show_if_no_docstring: false
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
