"""Part 1b: the map sets in rig UVs (diffuse, normal, AO, curvature, SH-AO); ``stage_tool`` writes them."""
