"""z3d.data"""
