"""Prediction heads on aggregated tokens: DPT (dense) and camera."""
