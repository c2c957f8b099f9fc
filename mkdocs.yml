# The jaxps documentation site: `mkdocs build --strict` (tests/test_docs.py builds it).
site_name: jaxps
site_description: Differentiable JAX photometric stereo for non-Lambertian (m-lobed) surfaces
docs_dir: docs
strict: true  # a warning (an unresolved cross-reference, a missing page) fails the build
exclude_docs: |
  hooks.py
  griffe_comments.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/weather-sunny
        name: Light mode

hooks:
  - docs/hooks.py  # the notebooks as examples, the CLI's --help pages

validation:
  nav:
    omitted_files: warn  # a new notebook or page must be put into the nav
    not_found: warn
  links:
    not_found: warn
    anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: "¶"
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [!relative $config_dir]
      check_paths: true  # a missing included file fails the build

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocs-jupyter:
      include: ["*.ipynb"]  # only notebooks (the default also takes .py and .md files)
      execute: false  # the test suite executes the notebooks (tests/test_notebooks.py)
      include_source: true
      cache: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]  # this checkout's jaxps, statically
          options:
            docstring_style: null  # Markdown docstrings (**Arguments:** ...), as optimistix
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: true
            separate_signature: true
            line_length: 90
            members_order: source
            group_by_category: false
            show_source: false
            show_bases: true
            merge_init_into_class: true
            heading_level: 3
            scoped_crossrefs: true
            filters: public  # __all__ where a module has one, else no leading underscore
            extensions:
              - docs/griffe_comments.py:HashColonComments  # `#:` comments document constants

nav:
  - Home: index.md
  - Conventions: conventions.md
  - Command line: cli.md
  - Examples:
      - notebooks/01_reflectance_maps.ipynb
      - notebooks/02_sphere_experiment.ipynb
      - notebooks/03_uniqueness_light_placement.ipynb
      - notebooks/04_reflectance_fitting.ipynb
      - notebooks/05_surfaces_integration.ipynb
  - API reference:
      - api/index.md
      - Reflectance maps and lobes: api/reflectance.md
      - Lights, geometry, rendering: api/rendering.md
      - Camera: api/camera.md
      - Solver and results: api/solver.md
      - Colour, one map per channel: api/colour.md
      - Several processes: api/distributed.md
      - Uniqueness: api/uniqueness.md
      - Integration to depth: api/integrate.md
      - Fitting maps and lights: api/fit.md
      - Reading and writing data: api/io.md
      - Synthetic surfaces: api/surfaces.md
      - Plotting: api/plotting.md
      - Command line (Python): api/cli.md
