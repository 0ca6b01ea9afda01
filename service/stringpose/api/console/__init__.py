"""The operator console: a browser page served by the control plane (static assets in ``static/``, shipped as
package data) and its decimated live stream (``frames.py``), built from the API's own Zenoh subscription (the
``CoreLink``'s latest pose and status), never from the core: a browser cannot slow the 1 kHz loop.

Routes: ``routers/console.py``. The page uses relative URLs only, so it works unchanged behind a reverse proxy
that serves the API under a sub-path. Docs: ``docs/console.md``.
"""

from pathlib import Path

STATIC_DIR = Path(__file__).resolve().parent / "static"
