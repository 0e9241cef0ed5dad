"""Real-robot stage: RealSense capture (live, recorded, virtual), segmentation, perception,
the xArm backend with its safety layer, and ``RealDriver``."""
