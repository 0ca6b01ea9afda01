"""The emulator (``stringpose emulator``): a DQLA board on UDP over a physical model of the rig, an emulated UR3
holding the helmet, an emulated scanner's sync lines, faults on command; its truth and commands on Zenoh."""
