"""z3d.heads"""
