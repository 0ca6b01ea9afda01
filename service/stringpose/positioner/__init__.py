"""The ground-truth positioner: the robot that holds the helmet for homing, calibration and evaluation (the
interface ``base.py``; the emulated UR3 ``emulated.py``; a real UR through ur_rtde ``ur.py``)."""
