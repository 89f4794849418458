"""z3d.world"""
