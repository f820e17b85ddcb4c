# The documentation site: `make docs` builds it strict into out/site; tests/test_docs.py builds it too
# and runs the examples of its pages. Pages under results/ (and those marked `render: true`) are
# rendered at build time from benchmarks/results/*.json and from the code by docs/hooks.py.
site_name: tlprob
site_description: Calibrated forecasts of human drivers near traffic lights
docs_dir: docs
strict: true

# docs/ also holds the build's own code: the hooks and the Griffe extension are not pages.
exclude_docs: |
  *.py
  __pycache__/

theme:
  name: material
  font: false          # no web fonts: the site builds and reads offline
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
  palette:
    - scheme: default
      primary: blue grey

hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # tlprob documents parameters that share a meaning together ("d, v: ...") and leaves
              # some parameters unannotated: neither is a markup error.
              warn_unknown_params: false
              warn_missing_types: false
            extensions:
              - docs/griffe_rst.py:RstToMarkdown
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            filters: ["!^_"]
            heading_level: 2

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences

# Math is typeset in the browser by MathJax where it can be reached; offline the TeX source shows.
extra_javascript:
  - javascripts/mathjax.js
  - javascripts/mathjax/tex-chtml.js

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Your data: guide/data.md
      - Your intersection, step by step: guide/real-data.md
      - The embedded corpus: guide/corpus.md
      - Tracking: guide/tracking.md
      - Forecasting: guide/forecasting.md
      - Conditioning, streaming and live: guide/conditioning.md
      - Evaluation and the report: guide/evaluation.md
      - Training the policies: guide/training.md
      - The dilemma-zone notebook: guide/notebook.md
      - Batch work on Dask: guide/distributed.md
      - Command line: guide/cli.md
  - Design:
      - Data flow: design/data-flow.md
      - The generative model: design/model.md
  - Results:
      - results/index.md
      - Policies: results/policy.md
      - Policies over seeds: results/policy-seeds.md
      - Forecast speed: results/forecast.md
      - Forecasting under load: results/threads.md
      - Tracking: results/tracking.md
      - GPS bias: results/gps-bias.md
      - Pass/stop at yellow: results/passstop.md
      - Pass/stop, streamed: results/streaming.md
      - Coverage, cross-fitted: results/coverage-crossfit.md
      - Calibrated forecasts: results/calibration.md
      - Another intersection's settings: results/shift.md
      - Fine-tuning: results/finetune.md
      - Speed bound: results/speed-bound.md
      - Realism of the drivers: results/realism.md
      - Unseen intersections: results/transfer.md
      - Data pipeline: results/data.md
      - Loaders: results/loaders.md
      - Batch work on Dask: results/distributed.md
  - API reference:
      - reference/index.md
      - tlprob: reference/tlprob.md
      - tlprob.data: reference/data.md
      - tlprob.tracking: reference/tracking.md
      - Forecaster: reference/forecaster.md
      - Forecast: reference/forecast.md
      - Policies: reference/policy.md
      - Evaluation: reference/evaluation.md
      - Batch work: reference/distributed.md
      - Configuration and errors: reference/errors.md
