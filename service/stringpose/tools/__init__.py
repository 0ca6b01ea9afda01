"""The operator's commands: home, calibrate, evaluate, watch, record, healthcheck, demo (``stringpose <command>``),
and ``run``, the supervisor of emulator, core and API on one machine (``tools/run.py``).

The client commands are clients like any other: the REST ones talk to the control plane through
``stringpose_client.rest``, the live ones subscribe to Zenoh through ``stringpose_client``.
"""
