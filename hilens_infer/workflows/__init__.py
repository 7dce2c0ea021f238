"""Workflows: what one command of ``hilens`` does, as one library call (the CLI parses its arguments, calls one of
these and prints). They may use every layer of the package but :mod:`hilens_infer.cli`.

* :mod:`.demo`: :func:`run_demo`, :class:`DemoConfig` (``hilens demo``);
* :mod:`.systematics`: :func:`run_systematics` (``hilens systematics``).
"""
from __future__ import annotations

from .demo import DEMO_LENS, DEMO_SOURCE, DemoConfig, run_demo
from .systematics import run_systematics

__all__ = ["DEMO_LENS", "DEMO_SOURCE", "DemoConfig", "run_demo", "run_systematics"]
