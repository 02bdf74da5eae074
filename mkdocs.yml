# The documentation site: `make docs` builds it into build/site with `mkdocs build --strict`.
# Everything it needs is local: no plugin fetches anything (no inventories, no social cards, no web fonts).
site_name: reptile-opt
site_description: Reptile meta-learning as a torch.optim optimizer, and depth-estimation recipes built on it
docs_dir: docs
site_dir: build/site
use_directory_urls: false

# The archived grids' cells (config, results and metrics of every run, tens of MB) stay in the
# repository, not in the site; the grids' tables.md, report.html and results.csv, which pages
# link, are kept.
exclude_docs: |
  grids/*/cells/

# The content column is widened (and long code lines wrap) in docs/stylesheets/extra.css.
extra_css:
  - stylesheets/extra.css

theme:
  name: material
  font: false  # the system's fonts: the site loads nothing from the web
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # The docstrings document parameters in prose ("min_depth, max_depth: ..."), and the
            # types live in the signatures: griffe's nits about those are not errors.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            # The public classes derive from private ones (reptile_opt._wrapper.WrappedOptimizer):
            # a "Bases:" line would name a class the reference does not document.
            show_bases: false

# Broken links are errors (strict); a page left out of the nav is reported, not refused.
validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn

nav:
  - Home: index.md
  - How-to guides:
      - Overview: howto/index.md
      - Evaluate and save the meta weights: howto/meta_weights.md
      - Choose L, α, β and the task mode: howto/hyperparameters.md
      - Lookahead as a special case: howto/lookahead.md
      - Mixed precision, DDP, FSDP2, DCP: howto/scale.md
      - Reproduce the paper: howto/reproduce.md
      - Extend it: howto/extend.md
      - Examples: examples.md
      - FAQ: faq.md
      - Glossary: glossary.md
  - Library:
      - Quickstart: quickstart.md
      - ReptileOptimizer: reptile_optimizer.md
      - Fine-grained tasks: tasks.md
      - The func layer: func.md
      - Property-testing your loop: testing.md
      - Integrations: integrations.md
      - Migration guides: migration.md
      - Comparison with other libraries: comparison.md
  - Depth prediction:
      - Depth recipes: recipes.md
      - Ablations: ablation.md
      - DepthNet and losses: models.md
      - ImageNet stand-in: standin.md
      - Datasets: datasets.md
      - Protocols: protocols.md
      - Metrics and geometry: depth.md
      - Depth-supervised NeRF: nerf.md
  - Measurements:
      - Results: results.md
      - Benchmark protocol: protocol.md
      - Benchmarks: benchmarks.md
      - Scaling: scaling.md
  - API reference:
      - reptile_opt: api/reptile_opt.md
      - reptile_opt.func: api/func.md
      - reptile_opt.testing: api/testing.md
      - depth_recipes: api/depth_recipes.md
      - depth_recipes.data: api/data.md
      - depth_recipes.recipes, pipeline, protocols: api/recipes.md
      - depth_recipes.ablate, stats, gates: api/ablate.md
      - depth_recipes.nerf: api/nerf.md
      - depth_recipes.standin: api/standin.md
      - Internals: api/internals.md
