"""Bridges from the stringpose wire contract to other ecosystems, each run as its own process.

``ros2``: the pose as ROS 2 topics through rmw_zenoh (``rmw_zenoh.py`` holds rmw_zenoh's key expressions,
liveliness tokens and attachment); ``foxglove``: a Foxglove WebSocket server with the pose, transforms and a 3D
scene of the rig. Both subscribe to the core's pose on Zenoh like any client and never touch the 1 kHz loop.
"""
