"""The axes a figure function draws into (the caller's, or one Axes on a new figure: the ``plots`` contract), and
saving a finished figure (what callers do, since figure functions write nothing)."""
from __future__ import annotations

import matplotlib.pyplot as plt

__all__ = ["figure_and_axes", "save_figure"]


def figure_and_axes(ax=None, figsize: tuple = (6.0, 4.5)):
    """(Figure, Axes): ``ax`` and its figure when given, else a new figure of ``figsize`` (inches) with one Axes."""
    if ax is not None:
        return ax.figure, ax
    return plt.subplots(figsize=figsize)


def save_figure(fig, path, dpi: int, **savefig_kw) -> None:
    """Write ``fig`` to ``path`` (format from the suffix) at ``dpi`` dots per inch, then close it (frees its memory
    in long runs); ``savefig_kw`` as for ``Figure.savefig`` (e.g. ``bbox_inches="tight"``)."""
    fig.savefig(path, dpi=dpi, **savefig_kw)
    plt.close(fig)
