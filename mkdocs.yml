# The documentation site: ./dev docs builds it into build/site (mkdocs build --strict, so every
# warning below fails the build). The reference pages are generated from the code:
#   python -m canflock.cli.reference > docs/reference/cli.md
#   python -m canflock.rig.reference scenario > docs/reference/scenario.md
#   python -m canflock.rig.reference sweep > docs/reference/sweep.md
# and tests/test_cli_reference.py, tests/test_docs_reference.py fail when they drift.
site_name: canflock
site_description: Robust synchronous control of several motors over a CAN bus
docs_dir: docs
site_dir: build/site
theme:
  name: readthedocs
nav:
  - Getting started: index.md
  - Architecture: architecture.md
  - Write your own controller: controllers.md
  - Write your own plant or profile: plants.md
  - The motor as a CANopen device: canopen.md
  - References:
      - Command line: reference/cli.md
      - Scenario files: reference/scenario.md
      - Sweep files: reference/sweep.md
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
markdown_extensions:
  - tables
  - toc:
      permalink: true
