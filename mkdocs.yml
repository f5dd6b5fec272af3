site_name: safe_rl
site_description: Safe reinforcement learning with control Lyapunov functions, as a TorchRL extension
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
hooks:
  - docs/hooks/repo_pages.py
exclude_docs: |
  hooks/
  *.json
  *.csv
nav:
  - Home: index.md
  - Concepts: concepts.md
  - Safety: safety.md
  - Sweeps on Ray: sweeps.md
  - Systems: systems.md
  - Config reference: config.md
  - Results: results.md
  - Reproduction: reproduction.md
  - Speed: speed.md
  - Table 1 (latest run): table1.md
  - API: api.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
