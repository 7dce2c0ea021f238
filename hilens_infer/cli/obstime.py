"""``hilens obstime``: MeerKAT observing time for an integrated HI detection (METHOD.md "Observing time").

Example::

    hilens obstime --flux 20 --z 0.725 --band uhf --galaxy-area 100 --json

Wiring: the main CLI calls :func:`register` with its ``add_subparsers()`` object; the sub-command
stores :func:`run` in ``args.func`` (exit code 0 on success, 2 on a bad input).
"""
from __future__ import annotations

import argparse
import json
import sys

from ..errors import InputError
from ..observe import BANDS, DEFAULT_ANTENNAS, DEFAULT_WEIGHT_RATIO, observing_time_hours
from ..units import VELOCITY_CONVENTIONS
from ._paths import flux_value

_UNITS = {
    "hours": "h", "seconds": "s", "point_source_hours": "h", "flux_jyhz": "Jy Hz", "nu_obs_mhz": "MHz",
    "dnu_hz": "Hz", "width_kms": "km/s", "sefd_jy": "Jy", "beam_area_arcsec2": "arcsec^2",
    "galaxy_area_arcsec2": "arcsec^2",
}


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``obstime`` sub-command to an argparse ``subparsers`` object; returns its parser."""
    p = subparsers.add_parser(
        "obstime",
        help="MeerKAT on-source time for a frequency-integrated HI detection",
        description="tau = (R SEFD / (w S_HI))^2 dnu / (2 N (N-1)) (1 + A_gal/A_beam)  (METHOD.md).",
    )
    p.add_argument("--flux", type=flux_value("--flux"), required=True,
                   help="lensed integrated HI flux S_HI: a plain number is Jy Hz; or quoted with a unit, "
                        "'3e-20 W m^-2', '40 mJy km/s' (converted at --z)")
    p.add_argument("--velocity-convention", choices=VELOCITY_CONVENTIONS, default="rest",
                   help="velocity of a Jy km/s flux: rest (default), optical or radio (hilens_infer.units)")
    p.add_argument("--z", type=float, required=True, help="HI redshift (nu_obs = 1420.405751768 MHz / (1+z))")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--sefd", type=float, help="SEFD per antenna [Jy]")
    src.add_argument("--band", choices=sorted(BANDS), type=str.lower,
                     help="preset band: SEFD table at nu_obs and default robust-0.5 beam")
    p.add_argument("--beam-area", type=float, default=None,
                   help="synthesized-beam area [arcsec^2] (default: the band's beam at nu_obs)")
    p.add_argument("--galaxy-area", type=float, default=0.0,
                   help="lensed image area above 1%% of its peak [arcsec^2] (default 0: unresolved)")
    p.add_argument("--snr", type=float, default=5.0, help="signal-to-noise of the integrated flux (default 5)")
    p.add_argument("--width-kms", type=float, default=200.0, help="rest-frame line width [km/s] (default 200)")
    p.add_argument("--antennas", type=int, default=DEFAULT_ANTENNAS,
                   help=f"number of antennas (default {DEFAULT_ANTENNAS})")
    p.add_argument("--weight-ratio", type=float, default=DEFAULT_WEIGHT_RATIO,
                   help=f"w_robust / w_nat (default {DEFAULT_WEIGHT_RATIO} for Briggs robust 0.5)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)
    return p


def _format_table(d: dict) -> str:
    width = max(len(k) for k in d)
    lines = []
    for k, v in d.items():
        if k == "notes":
            continue
        if isinstance(v, float):
            vs = f"{v:.6g}"
        else:
            vs = "-" if v is None else str(v)
        unit = _UNITS.get(k, "")
        lines.append(f"{k:<{width}}  {vs}{(' ' + unit) if unit and v is not None else ''}")
    for note in d.get("notes", []):
        lines.append(f"note: {note}")
    return "\n".join(lines)


def run(args) -> int:
    """Compute and print the observing time for parsed ``args``; returns the exit code."""
    try:
        from ..units import flux_to_jyhz

        flux = flux_to_jyhz(args.flux, args.z, convention=args.velocity_convention, what="--flux")
        res = observing_time_hours(
            flux_jyhz=flux, z=args.z, sefd_jy=args.sefd, band=args.band,
            beam_area_arcsec2=args.beam_area, galaxy_area_arcsec2=args.galaxy_area, snr=args.snr,
            width_kms=args.width_kms, antennas=args.antennas, weight_ratio=args.weight_ratio,
        )
    except InputError as exc:
        print(f"hilens obstime: error: {exc}", file=sys.stderr)
        return 2
    d = res.to_dict()
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print(_format_table(d))
    return 0
