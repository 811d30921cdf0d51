"""Writing matplotlib figures as PNGs atomically (shared.base.files)."""

from __future__ import annotations

from pathlib import Path

from shared.base.files import atomic_path


def save_figure(fig, path: Path, dpi: int = 110) -> Path:
    import matplotlib.pyplot as plt

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return path
