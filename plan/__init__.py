"""Planning on any robot: the Driver protocol and the probe-then-MPC executor.

``driver`` (what the executor needs from a robot, simulated or real), ``mpc``
(candidate tool motions, batched rollouts through a predictor, the Chamfer cost and
the choice), ``episode`` (one trial: probe, plan, execute, observe, replan, and its
log), ``trials`` (``more run``: many trials and their summaries) and ``report``
(``more report``: success tables and plots).
"""
