"""z3d.geometry"""
