"""argparse ``type=`` checks of output paths: a bad destination fails while the arguments are parsed, before any
work (:mod:`hilens_infer.outputs` does the checks)."""
from __future__ import annotations

import argparse

from ..errors import InputError
from ..outputs import check_output_dir, check_output_file


def output_file(*suffixes: str, what: str = "--out"):
    """An argparse type: a writable file path (its folder created), optionally with one of ``suffixes``."""
    def check(value: str):
        try:
            return str(check_output_file(value, what, suffixes=tuple(s.lower() for s in suffixes)))
        except InputError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    check.__name__ = "output file"
    return check


def output_dir(what: str = "--out"):
    """An argparse type: a folder that exists or can be created, and can be written into."""
    def check(value: str):
        try:
            return str(check_output_dir(value, what))
        except InputError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    check.__name__ = "output folder"
    return check


def int_at_least(lo: int, what: str, why: str = ""):
    """argparse type: an integer >= ``lo``, refused while the arguments are parsed (``why`` says where the
    bound comes from)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what}: an integer expected, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{what} must be >= {lo}{' (' + why + ')' if why else ''}, got {v}")
        return v
    return parse


def finite_float(what: str, lo: float | None = None, lo_open: bool = False):
    """argparse type: a finite number (optionally > or >= ``lo``), refused while the arguments are parsed."""
    import math

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what}: a number expected, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{what} must be a finite number, got {text!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise argparse.ArgumentTypeError(f"{what} must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
        return v
    return parse


def emulator_draws(what: str):
    """argparse type of a number of simulated draws that one emulator is fitted and validated on (20 % held
    out): at least :func:`hilens_infer.emulator.min_simulated_draws` (375), checked while the arguments are parsed."""
    def parse(text: str) -> int:
        from ..emulator import min_simulated_draws

        n = min_simulated_draws()
        return int_at_least(n, what, f"the emulator fit needs {n}: {n - round(0.2 * n)} fitted after 20 % are "
                                     f"held out for its validation")(text)
    return parse


def flux_value(option: str):
    """argparse type of a flux option (``--flux``, ``--sigma``): a plain number (Jy Hz) or a quantity with an
    accepted unit (W m^-2, Jy km/s, mJy km/s, ...; :func:`hilens_infer.units.parse_flux`), returned as a float or
    an astropy Quantity for :func:`hilens_infer.units.flux_to_jyhz`; anything else is refused while the
    arguments are parsed, naming ``option`` and the accepted units."""

    def parse(text):
        from ..units import parse_flux

        try:
            return parse_flux(text, what=option)
        except InputError as exc:  # argparse prefixes "argument --flux: " itself
            raise argparse.ArgumentTypeError(str(exc).removeprefix(f"{option}: ")) from None

    parse.__name__ = f"flux ({option})"
    return parse
