"""Camera geometry: quaternions, the VGGT pose encoding, back-projection, alignment, trajectories."""
