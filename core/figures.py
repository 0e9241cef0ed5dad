"""Figures for people: one place that picks matplotlib's file backend and saves atomically.

Every plot in the toolkit is drawn through :func:`pyplot` (the headless ``Agg``
backend, chosen once, so no display is ever needed) and written with
:func:`save_figure` (temporary name, then rename, so a crash never leaves half
an image under the real name). The figure is closed after saving.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import Any

from more.core.io import atomic_path


def pyplot() -> ModuleType:
    """``matplotlib.pyplot`` on the headless Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path | str, *, dpi: int = 100) -> Path:
    """Write ``fig`` to ``path`` atomically (format from the suffix: .png, .pdf), then close it."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=fmt)
    pyplot().close(fig)
    return path
