"""A study's figures as bytes that the same data reproduce exactly: matplotlib's Agg backend, a fixed
resolution and no software stamp in the PNG (tests compare committed figures byte for byte)."""

from __future__ import annotations

import io


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display; the same pixels on every machine)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def png_bytes(fig) -> bytes:
    """``fig`` as PNG bytes at 100 dpi, without a software stamp; the figure is closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    pyplot().close(fig)
    return buf.getvalue()
