"""One home and one style for every figure: a headless ``matplotlib.figure.Figure`` rendered by
the Agg canvas. pyplot (its global figure registry, its GUI backends, its need for
``matplotlib.use``) is never imported, so figures can be drawn from any thread and no figure
outlives its function.

Figures of a run are ``coordinator.analysis.run_figures``; the experiment's heat map and the
bench's scaling plot are drawn with the same helpers next to their tables.
"""

from __future__ import annotations

from pathlib import Path

from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

FIGURE_SIZE_IN = (6.4, 4.8)


def figure_size_px(dpi: int, size_in: tuple[float, float] = FIGURE_SIZE_IN) -> tuple[int, int]:
    """(width, height) in pixels of a figure of ``size_in`` inches saved at ``dpi``."""
    return round(size_in[0] * dpi), round(size_in[1] * dpi)


def new_figure(dpi: int, size_in: tuple[float, float] = FIGURE_SIZE_IN) -> Figure:
    fig = Figure(figsize=size_in, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)  # attach the Agg canvas: rendering needs no pyplot, no display
    return fig


def save_png(fig: Figure, path: Path, dpi: int) -> Path:
    # No bbox_inches="tight": it would change the documented pixel size.
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, format="png")
    return path


def no_data(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")
