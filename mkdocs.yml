site_name: dualmpc
site_description: Dual model predictive control and the separation principle, a reference implementation
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - toc.follow
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: light mode

nav:
  - Home: index.md
  - Usage: usage.md
  - Results file: results.md
  - Decisions: decisions.md
  - Equation map: equations.md
  - Findings: findings.md
  - Parameter sweeps: sweeps.md
  - Bayes-optimal control: bayes.md
  - Errors and guarantees: errors.md
  - Backends: backends.md
  - Performance: performance.md
  - Architecture: architecture.md
  - API reference: api.md

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

# broken links and anchors between pages fail `mkdocs build --strict`
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
