"""z3d.backbones"""
