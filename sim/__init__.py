"""Simulation stage: scenes (pybullet, SAPIEN), assets, interactions and dataset generation."""
