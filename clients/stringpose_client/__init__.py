"""stringpose_client: what a user of the rig needs without the service: the wire contract (``messages``), a Zenoh
session (``session``), the pose subscriber and its watchdog, the recorder and the recording reader, the REST client.
It never imports ``stringpose``."""
