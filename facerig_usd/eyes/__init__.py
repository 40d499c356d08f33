"""The eyes (Part 4, "Eyes"): each shape's ambient occlusion of the eyeballs baked in lat-long space,
compressed with PCA and driven by the height of the joints around the eyes."""
