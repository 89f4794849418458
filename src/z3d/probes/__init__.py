"""Probes of what a frozen 3DFM's tokens know.

- :mod:`~z3d.probes.ldi`: the linear layered-depth (LDI) probe of paper §3.1 and its
  dataset-average baseline (``z3d probe ldi``).
- :mod:`~z3d.probes.layers`: the layer-subset analysis of supplement §5, which decodes target
  tokens through every subset of the DPT taps (``z3d analyze layers``).
"""
