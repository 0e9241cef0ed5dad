"""Camera rigs: ChArUco boards, joint rig calibration and cloud fusion.

``board`` (the board spec, its true-scale PDF, detection), ``rig`` (``more calib
rig`` and ``more calib check``: every camera's pose in the board's or the robot's
frame, with held-out and ground-truth checks), ``report`` (the report folder's plots)
and ``fusion`` (``more fuse``: masked RGB-D views into one object cloud, and the
frame-to-frame tracking that keeps its points in correspondence).
"""
