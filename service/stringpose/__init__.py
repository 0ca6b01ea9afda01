"""stringpose: the 6-DOF pose of a helmet from six string encoders, for robotic PET imaging.

The packages are the rooms of docs/architecture.md, on the floors pyproject.toml's import contracts check: the
processes (``core``, ``api``, ``emulator``, ``bridges``) over the domain (``calibration``, ``kinematics``, ``fpga``,
...); ``cli`` finds each command's module by name. The wire contract is ``stringpose_client.messages``.
"""
