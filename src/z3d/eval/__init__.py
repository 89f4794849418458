"""Evaluation: pure metric functions (:mod:`z3d.eval.metrics`) and, later, the table runner.

Importing this package has no side effects and imports no submodule.
"""
