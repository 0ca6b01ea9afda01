"""Exporting a recording (for image reconstruction; and MCAP for Foxglove / ROS 2): one module per format, and
the registry ``--to`` reads.

Every writer is ``write(recording_path, out_path, options: ExportOptions) -> ExportReport`` (``options.py``);
the shared steps -- reading what is intact (``samples.py``), the scanner's clock (the sync mapping), scanner
coordinates (the registration, ``transforms.py``), motion frames (``frames.py``) -- are in those modules. To add a
format: a module with ``write`` and a line in :data:`WRITERS`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

# --to name -> module (imported when used: petsird only loads for --to petsird)
WRITERS: dict[str, str] = {
    "csv": "stringpose.export.csv",
    "castor": "stringpose.export.castor",
    "yrt-pet": "stringpose.export.yrt_pet",
    "petsird": "stringpose.export.petsird",
    "mcap": "stringpose.export.mcap",  # Foxglove and ROS 2 tooling (every sample; docs/foxglove.md)
}


def writer(name: str) -> Callable:
    """The ``write`` function of format ``name``; KeyError naming the formats for an unknown one."""
    if name not in WRITERS:
        raise KeyError(f"unknown export format {name!r}; one of {', '.join(WRITERS)}")
    return importlib.import_module(WRITERS[name]).write
