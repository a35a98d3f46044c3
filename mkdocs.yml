# The documentation site: `make docs` builds it into site/ (mkdocs build --strict: any warning,
# a broken link or anchor included, fails the build).
site_name: PROSE
site_description: Registration of two captures of one indoor space, with object-level scene graphs
docs_dir: docs
site_dir: site
theme:
  name: mkdocs
  navigation_depth: 3
  highlightjs: false  # the theme would load highlight.js from a CDN: the site must read offline
# The API reference page renders openapi/openapi.json with the Swagger UI files that the
# mkdocs-swagger-ui-tag package ships (no CDN); docs/hooks.py copies the spec into the site.
plugins:
  - search
  - swagger-ui-tag
hooks:
  - docs/hooks.py
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Command line: cli.md
  - Input formats: formats.md
  - The result document: result.md
  - Stage artifacts: artifacts.md
  - Pipeline and backends: pipeline.md
  - Foundation models and the VLM: models.md
  - Benchmarks: benchmarks.md
  - Service: service.md
  - HTTP API reference: api.md
  - Deployment: deployment.md
  - Security and configuration: security.md
  - Layout: layout.md
