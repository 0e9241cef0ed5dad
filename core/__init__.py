"""Shared foundations: geometry, frames, the episode format and atomic file I/O."""
