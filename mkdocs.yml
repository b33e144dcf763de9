site_name: bullet_cbf
site_description: A pybullet testbed for causality-based parametric CBF multi-vehicle interaction
docs_dir: docs
site_dir: site
theme:
  name: readthedocs
  navigation_depth: 3
nav:
  - Home: index.md
  - Running a trial: outputs.md
  - The physical world: physics.md
  - Controllers: controllers.md
  - Barrier forms and safety: barriers-and-safety.md
  - Sensing and estimation: sensing.md
  - Causality and learning: causality-learning.md
  - Gymnasium and PettingZoo: envs.md
  - Reinforcement learning: rl.md
  - Scripting and the Python API: scripting.md
  - Batches and reproductions: experiments.md
  - Falsification: falsification.md
  - Benchmarks: benchmarks.md
  - Layout: layout.md
  - Development: development.md
# --strict turns every warning into an error; these make a missing page, a missing
# anchor or a page left out of the nav a warning.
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
