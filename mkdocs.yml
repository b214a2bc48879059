site_name: torchgesture
site_description: Retrieve prototypical gestures from motion capture with a few examples, relate them to discourse functions, synthesize them from speech.
repo_name: torchgesture
docs_dir: docs
exclude_docs: |
  hooks/
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/doctest_fences.py:DoctestFences
            docstring_options:
              # shapes and meaning go in the text; types where the signature has them
              warn_missing_types: false
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 2
            merge_init_into_class: true
nav:
  - Home: index.md
  - Installation: install.md
  - Data formats:
      - Motion: data-formats-motion.md
      - Annotations and audio: data-formats-annotations.md
  - Architecture: architecture.md
  - Retrieval stages: stages.md
  - DTAK: dtak.md
  - Retrieval: retrieval.md
  - Discourse functions: analysis.md
  - Recipes: recipes.md
  - Synthetic corpus: synthetic-corpus.md
  - Speech-driven DBN: dbn.md
  - Rendering: rendering.md
  - Generators and scale-out: models.md
  - Learned retrieval: learned-retrieval.md
  - Results: results.md
  - Retrieval vs peers: results-peers.md
  - "Retrieval vs peers, every held-out corpus (verdict)": results-heldout.md
  - Benchmarks: benchmarks.md
  - API reference: api.md
