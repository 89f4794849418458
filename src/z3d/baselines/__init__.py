"""Baselines the paper compares Z3D with (DECISIONS.md §10–12).

- :mod:`~z3d.baselines.reprojection`: source depth z-buffered into the target camera, holes
  filled by the nearest observed pixel (§11).

Importing this package has no side effects; each baseline is imported from its own module.
"""
