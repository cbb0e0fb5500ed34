"""Motion in: takes (BVH, TRC, C3D) as poses of the solved skeleton, and the retargeting of another skeleton's
angles onto it (docs/baking.md).
"""
