site_name: midas-loss
site_description: MIDAS ground-truth distributions for stereo matching in PyTorch
repo_url: https://github.com/midas-loss/midas-loss
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: alphabetical
            show_if_no_docstring: true
            show_submodules: false
            heading_level: 2
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
nav:
  - Home: index.md
  - Guides:
      - Architecture: architecture.md
      - Adapters: adapters.md
      - Baselines: baselines.md
      - Generation: generation.md
      - Online targets: online.md
      - Evaluation: evaluation.md
      - OpenStereo: openstereo.md
      - Mini pipeline: mini_pipeline.md
      - Study: study.md
      - Performance: performance.md
  - API reference:
      - midas_loss: api/midas_loss.md
      - midas_loss.io: api/io.md
      - midas_loss.datasets: api/datasets.md
      - midas_loss.official: api/official.md
      - midas_loss.adapters: api/adapters.md
      - midas_loss.openstereo: api/openstereo.md
      - midas_loss.toy: api/toy.md
      - midas_loss.cli: api/cli.md
