"""The axes a figure function draws into: the caller's, or one Axes on a new figure (the ``plots`` contract)."""
from __future__ import annotations

import matplotlib.pyplot as plt

__all__ = ["figure_and_axes"]


def figure_and_axes(ax=None, figsize: tuple = (6.0, 4.5)):
    """(Figure, Axes): ``ax`` and its figure when given, else a new figure of ``figsize`` (inches) with one Axes."""
    if ax is not None:
        return ax.figure, ax
    return plt.subplots(figsize=figsize)
