"""The MoRE world model, its baselines, training and metrics (not built yet)."""
