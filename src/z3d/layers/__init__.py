"""z3d.layers"""
