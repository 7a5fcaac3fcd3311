"""matplotlib, from the ``analysis`` extra, drawing to files (no display)."""

from __future__ import annotations

from typing import Any

EXTRA_HINT = "pip install 'friction-estimator[analysis]'"
"""What installs the plotting library."""


def pyplot() -> Any | None:
    """``matplotlib.pyplot`` on the file-only Agg backend, or None if matplotlib is missing."""
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
