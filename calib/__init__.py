"""Camera-rig calibration and cloud fusion (not built yet)."""
