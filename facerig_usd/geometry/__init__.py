"""USD-free geometry and image helpers that every stage and the synthetic-data generator share.

Functions on numpy arrays (points (N, 3), triangles (T, 3), corner UVs (T, 3, 2), images (H, W, C) with row 0
at v = 1): barycentrics, UV rasterizing and lookup, closest points on meshes, Laplacians and normals, welding
and cleaning, mesh reading, the texture projection into rig UVs and the optical flow on it. Nothing here imports
a stage package, USD or the synthetic-data generator.
"""
__all__: list[str] = []
