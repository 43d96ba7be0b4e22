# The docs site: `pip install -e '.[docs]' && mkdocs build --strict` (.ci/run does, into a
# temporary directory). The reference pages are generated from the code at build time
# (docs/gen_parts.py); the API pages from the docstrings (mkdocstrings).
site_name: rtloop
site_description: Real-time data-acquisition control loops in Python, with hardware-in-the-loop emulation
docs_dir: docs
exclude_docs: |
  *.py
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  font: false  # the system's fonts: the site needs no network to render
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy

extra_css:
  - stylesheets/extra.css

hooks:
  - docs/gen_parts.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            preload_modules: [drivers, emulator]  # rtloop exports their base classes
            extensions:
              - !relative $config_dir/docs/gen_roles.py:SphinxRoles
            preload_modules: [drivers, emulator]  # rtloop re-exports their classes
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: true
            separate_signature: false
            show_if_no_docstring: true
            members_order: source
            filters: ["!^_"]
            heading_level: 3

nav:
  - Home: index.md
  - Tutorial: tutorial.md
  - How-to guides:
      - Tune a running loop: how-to/tuning.md
      - Write a controller, driver, plant or signal: how-to/plugins.md
      - Command interfaces and laws across joints: how-to/command-interfaces.md
      - Identify the actuator: how-to/identify.md
      - Bring up a rig: how-to/bringup.md
      - A real card through comedi: how-to/comedi.md
      - A VESC on CAN: how-to/vesc.md
      - A CiA 402 drive on CANopen: how-to/cia402.md
      - An ODrive on CAN: how-to/odrive.md
      - The emulator by hand: how-to/emulator.md
      - Real-time set-up: how-to/realtime.md
      - CURVE across hosts: how-to/curve.md
      - Sweeps on a Dask cluster: how-to/cluster.md
      - Foxglove, PlotJuggler, MATLAB: how-to/foxglove.md
  - Reference:
      - Configuration keys: reference/config.md
      - Commands: reference/cli.md
      - Python API: reference/api.md
      - Exit codes: reference/exit-codes.md
      - Endpoints: reference/endpoints.md
      - Files and messages: reference/formats.md
  - Explanation:
      - The architecture: explanation/architecture.md
      - Safety: explanation/safety.md
      - The clocks: explanation/clocks.md
      - The emulated hardware: explanation/emulator.md
      - The security model: explanation/security.md
