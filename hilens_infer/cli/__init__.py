"""The ``hilens`` command line: one module per command group, each with ``register(subparsers)``.

Each ``register`` adds its parsers and sets ``func`` (``func(args) -> int`` exit code).
Errors of the package (:class:`~hilens_infer.errors.HilensError`) print as one clear line and
exit with status 2; anything else is a bug and shows its traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .._version import __version__
from ..errors import HilensError

#: command-group modules, in the order they appear in ``hilens --help``
COMMAND_MODULES = ("magnify", "lens", "simulate", "emulate", "systematics", "obstime", "demo", "calibrate",
                   "population", "survey", "cache")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (modules that are not installed yet are skipped)."""
    parser = argparse.ArgumentParser(
        prog="hilens",
        description="Ray-trace HI disks through cluster lens models and infer intrinsic HI masses.")
    parser.add_argument("--version", action="version", version=f"hilens-infer {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"{__name__}.{name}":
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hilens`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        from ..jaxcache import enable as enable_jax_cache
        from ..settings import check_environment

        check_environment()           # HILENS_* variables, before any work
        enable_jax_cache()            # persistent compilation cache (HILENS_JAX_CACHE, HILENS_JAX_CACHE_DIR)
        return int(args.func(args) or 0)
    except HilensError as exc:
        print(f"hilens: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"hilens: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
