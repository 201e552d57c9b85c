site_name: sysid_jax
site_description: Identify the physics of a motor-driven Furuta pendulum from data, on JAX, and explain the sim-to-real gap.
repo_name: sysid_jax
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.inlinehilite

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            # Our docstrings are Markdown with "**Arguments:**" bullet lists (equinox's style),
            # rendered as written rather than parsed into sections.
            docstring_style: null
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 3

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Guide:
      - The six parameters: parameters.md
      - The energy method: energy.md
      - Trajectory matching: shooting.md
      - Across devices: scale.md
      - Diagnosing the gap: diagnosis.md
      - Designing the experiment: design.md
      - Recording from a rig: recorder.md
      - The wire protocol: protocol.md
  - Reference:
      - Command line: cli.md
      - Python API: api.md
      - Layout: layout.md
  - Benchmarks: benchmarks.md
  - Lab notes: notes.md
  - Design notes:
      - The model: design/model.md
      - Signals and data: design/signals-and-data.md
      - Simulation: design/simulation.md
      - Estimation: design/estimation.md
      - Judging: design/judging.md
      - Design of experiments: design/design-of-experiments.md
      - The rig: design/rig.md
      - The command line: design/cli.md
