"""Fixtures shared by the pure tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from pm_ilc_tools import figures


@pytest.fixture
def drawn(monkeypatch):
    """Keep the figures instead of writing them: the list of every figure drawn."""
    kept = []

    def keep(fig, path: Path) -> Path:
        fig.canvas.draw()
        kept.append(fig)
        return path

    monkeypatch.setattr(figures, "_save", keep)
    yield kept
    for fig in kept:
        figures.plt.close(fig)
