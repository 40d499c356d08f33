"""Regions: a partition of unity over the rig's vertices, for the regional PCA and the per-region mocap solve."""
__all__: list[str] = []
