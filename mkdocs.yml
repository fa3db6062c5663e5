# The documentation site: `mkdocs serve` to browse it, `mkdocs build --strict` (.ci/docs)
# to check it. Pages under docs/; the README's sections, benchmarks/NOTES.md and the
# notebooks are included, not copied, so that the site cannot drift from them.
site_name: manifold_jax
site_description: Newton's method on SO(3) and the manifolds built on it (Taylor & Kriegman, 1994), in JAX.
docs_dir: docs
# Not `strict: true` here, so that `mkdocs serve` keeps serving while a page has a
# broken link; .ci/docs builds with --strict.

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      toggle: { icon: material/brightness-7, name: Dark mode }
    - scheme: slate
      toggle: { icon: material/brightness-4, name: Light mode }

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: "¤"
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  # `--8<-- "README.md:section"` includes a marked section of a file in the repository
  # (paths from the repository root, where mkdocs runs); a missing file or section
  # fails the build.
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  # The notebooks are stored without outputs (each .ipynb is generated from its
  # jupytext source notebooks/NN_name.py); the site executes them as it builds, so
  # that their pages show the outputs and figures (a cell that raises fails the build;
  # a few minutes on 2 cores). `MKDOCS_EXECUTE=false mkdocs serve` skips it.
  # `custom_mathjax_url`: the MathJax that the notebook pages load for the config
  # block nbconvert writes (MathJax 2's); without it mkdocs-jupyter writes an empty
  # `<script src="">` and the pages show raw LaTeX (danielfrg/mkdocs-jupyter#212).
  - mkdocs-jupyter:
      execute: !ENV [MKDOCS_EXECUTE, true]
      allow_errors: false
      include: ["notebooks/*.ipynb"]
      include_source: true
      custom_mathjax_url: "https://cdnjs.cloudflare.com/ajax/libs/mathjax/2.7.7/latest.js?config=TeX-AMS_CHTML-full,Safe"
      cache: false   # no .cache/ in the tree
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            # The docstrings are markdown with **Arguments:** / **Returns:** lists, not
            # Google or NumPy sections: render them as written.
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_if_no_docstring: true   # fields such as SO3.wxyz, and methods documented by name
            show_bases: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true

# Code blocks and notebook outputs wrap instead of overflowing the column.
extra_css:
  - stylesheets/wrap.css

# The notebooks' .py sources (jupytext pairs of the .ipynb pages) and their config.
exclude_docs: |
  notebooks/*.py
  notebooks/jupytext.toml

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Conventions: conventions.md
  - Notebooks:
      - Overview: examples.md
      - 01 Quickstart: notebooks/01_quickstart.ipynb
      - 02 The paper's example: notebooks/02_paper_example.ipynb
      - 03 Euler angles vs charts: notebooks/03_euler_vs_charts.ipynb
      - 04 Related manifolds: notebooks/04_related_manifolds.ipynb
      - 05 Batch and differentiate: notebooks/05_batch_and_differentiate.ipynb
      - 06 A pose graph from a g2o file: notebooks/06_pose_graph.ipynb
  - API reference:
      - Overview: api.md
      - Solving: api-solving.md
      - Manifolds: api-manifolds.md
      - Robust losses: api-losses.md
      - Uncertainty and optax: api-uncertainty.md
      - Objectives: api-objectives.md
  - Design notes: design.md
  - Benchmarks:
      - Summary: benchmarks.md
      - Notes: benchmark-notes.md
