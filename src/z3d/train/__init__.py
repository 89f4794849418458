"""Training: one accelerate loop shared by every model (backbone, Z3D, DD, LVSM)."""
