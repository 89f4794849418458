"""z3d.cli"""
