"""The operator's commands: home, calibrate, evaluate, watch, record, healthcheck, demo (``stringpose <command>``).

They are clients like any other: the REST ones talk to the control plane through
``stringpose_client.rest``, the live ones subscribe to Zenoh through ``stringpose_client``.
"""
