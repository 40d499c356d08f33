"""Part 3: the mocap solve: 6-channel joint offsets, NNLS per region, weight and texture-weight curves."""
