"""The MoRE world model and what trains and scores it.

``world_model`` (the mixture of motion experts: a gate over rigid, deformable and
grasp experts that predict the object's next clouds from its history and the tool's
motion), ``encoders`` and ``experts`` (its parts), ``config`` (the named sizes),
``data`` (episode windows from shards), ``train`` (``more train``), ``checkpoint``
and ``weights`` (safetensors weights beside a JSON config) and ``metrics``
(``more eval``: Chamfer, rigidity and Laplacian errors per regime).
"""
