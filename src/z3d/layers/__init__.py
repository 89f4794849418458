"""Shared transformer building blocks (attention, MLP, RoPE, LayerScale, blocks)."""
