"""Real-robot stage: RealSense cameras, segmentation, the arm driver (not built yet)."""
