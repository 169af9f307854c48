"""Reading and writing: frames, PLY, cameras, depth maps, video, rerun."""
