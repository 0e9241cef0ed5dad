"""The Driver protocol and the probe-then-MPC executor (not built yet)."""
