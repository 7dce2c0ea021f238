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
