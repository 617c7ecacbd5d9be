# The documentation site: `make docs` builds it into site/ with --strict (a broken link fails).
site_name: crowdpath
site_description: Robot paths through pedestrian crowds described as flow fields
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
validation:
  links:
    not_found: warn
    absolute_links: warn
    unrecognized_links: warn
    anchors: warn
nav:
  - Home: index.md
  - Using the service:
      - API and options: api.md
      - Errors: errors.md
      - Uploads: uploads.md
      - Occupancy maps: maps.md
      - Viewer: viewer.md
      - Route graphs (Nav2): route-graphs.md
      - Nav2 and Open-RMF: nav2.md
      - A Nav2 site, end to end: nav2-integration.md
      - Generated clients (Python): clients.md
      - Generated clients (TypeScript): typescript-client.md
  - Crowds:
      - Estimation from pedestrians: estimation.md
      - Time-dependent flows: time.md
  - Operating:
      - Deployment: deployment.md
      - Reliability: reliability.md
      - Performance: performance.md
  - Research:
      - The paper's scenarios: scenarios.md
      - Experiments: experiments.md
      - Experiments, unrefined: experiments_unrefined.md
  - The library: library.md
