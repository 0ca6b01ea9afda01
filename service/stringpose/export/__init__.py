"""Converting recordings to other formats (``mcap.py``: MCAP for Foxglove and ROS 2 tooling)."""
