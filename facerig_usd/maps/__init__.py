"""Maps: scan textures projected into the rig's UVs, and the optical flow that fixes texture swimming."""
