"""MoRE toolkit: simulation data, camera rigs, a mixture-of-motion-experts world model, MPC.

The top-level folders of the repository (core/, sim/, ...) are the subpackages
``more.core``, ``more.sim``, ... (see pyproject.toml).
"""

__version__ = "0.1.0"
