"""The pose in other tools' message types: ROS 2 (``ros2_messages``: PoseStamped, DiagnosticArray, their CDR) and
Foxglove (``foxglove_messages``: pose, transforms, the 3D rig, status).

Built from a ``stringpose_client.messages`` sample (rotations from ``kinematics/rotations.py``): the live bridges
(``bridges/``) and the MCAP export (``export/mcap.py``) both stand above this package, so a recording looks the same
as the live rig.
"""
