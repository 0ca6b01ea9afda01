"""Event-level motion correction (``stringpose correct``): each list-mode event's line of response moved by the
head's pose at its time back to the reference pose, re-binned to the nearest detector pair of the scanner.

``scanner.py`` the crystal table and re-binning; ``poses.py`` the head's pose at a list-mode time (the recording on
the scanner's clock, as the export reads it).
"""
