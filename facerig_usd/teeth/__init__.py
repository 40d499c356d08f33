"""The teeth (the talk's Part 4, "Teeth"): AO from a light in front, per shape, PCA-compressed and driven by the
mouth joints' Y; ``facerig teeth``."""
