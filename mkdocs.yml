site_name: aci
site_description: Decentralized actor-critic-identifier approximate optimal control for networks of agents
docs_dir: docs
site_dir: site
strict: true
# --strict turns warnings into errors; links to missing pages and missing anchors are warnings.
validation:
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

# docs/*.py are the build's own code (the config-reference generator and its hook), not pages.
exclude_docs: |
  *.py
  __pycache__/

hooks:
  - docs/hooks.py

markdown_extensions:
  - attr_list
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2

# Add a page by adding a line; the results pages sit in their own section.
nav:
  - Home: index.md
  - Your first network: tutorial.md
  - User guide: guide.md
  - Troubleshooting: troubleshooting.md
  - Config reference: config.md
  - The method: method.md
  - Extending aci: extending.md
  - Architecture: architecture.md
  - The concurrent identifier: concurrent_identifier.md
  - The optimality gauge: gauge.md
  - The Nash oracle: nash.md
  - Sweeps: sweeps.md
  - Results:
      - The five-agent experiment: results/five-agents.md
      - Robustness: results/robustness.md
      - The paper's gains: results/paper-gains.md
      - "The gain search: all trials": results/gain-search.md
      - Stiffness: results/stiffness.md
      - Deeper critics: results/deeper-critics.md
      - Performance: results/performance.md
      - The JAX baseline: jax_baseline.md
      - Learning without a probe: results/extrapolation.md
      - Random graphs: results/random-graphs.md
      - Communication faults: results/faults.md
  - API reference: api.md
  - Changelog: changelog.md
