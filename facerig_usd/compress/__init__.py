"""Part 2: compression of the animated maps: PCA, regional weights, BC7 textures, the memory budget."""
