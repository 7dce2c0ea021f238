"""``hilens magnify``: the lensed image, mu_HI and flux of one HI disk behind a lens model."""
from __future__ import annotations

from ._paths import output_file

import json
import math

from ..errors import InputError
from ..validate import in_range


def register(sub) -> None:
    """Add the ``magnify`` command."""
    p = sub.add_parser("magnify", help="magnification and lensed image of one HI disk",
                       description="Ray-trace one Obreschkow HI disk through a lens model (Planck15 cosmology).")
    p.add_argument("--lens", required=True,
                   help="analytic spec (e.g. 'sis:theta_e=30,ra=39.97,dec=-1.58', components joined by '+'), "
                        "a Lenstool .par file (best.par or best.par#17), or HFF maps 'X.fits,Y.fits'")
    p.add_argument("--z-lens", type=float, default=None, help="lens redshift (required for analytic specs and maps)")
    p.add_argument("--source-ra", type=float, required=True, help="source RA (deg)")
    p.add_argument("--source-dec", type=float, required=True, help="source Dec (deg)")
    p.add_argument("--z", type=float, required=True, help="source redshift")
    p.add_argument("--log-mhi", type=float, required=True, help="log10 intrinsic HI mass (Msun)")
    p.add_argument("--inc", type=float, required=True, help="disk inclination, deg (0 = face on)")
    p.add_argument("--pa", type=float, required=True, help="PA of the projected major axis, deg East of North")
    p.add_argument("--rc", type=float, default=math.exp(-0.1), help="H2/HI pressure ratio R_c (default e^-0.1)")
    p.add_argument("--pixel", type=float, default=None, help="image-plane pixel, arcsec (default 0.1)")
    p.add_argument("--supersample", type=int, default=None, help="sub-rays per pixel per axis (default 2)")
    p.add_argument("--search", type=float, default=None, help="half-size of the image search box, arcsec")
    p.add_argument("--image", default=None, type=output_file(".fits", ".fit", ".fts", what="--image"), help="write the lensed image to this FITS file (Jy Hz/arcsec^2)")
    line = p.add_argument_group("the 21-cm line (from the same rays; docs/velocity.md)")
    line.add_argument("--spectrum", default=None, type=output_file(".csv", what="--spectrum"),
                      help="write the intrinsic and lensed line to this CSV: freq_mhz, velocity_kms (source frame), "
                           "radio/optical velocities, flux_intrinsic_jy, flux_lensed_jy, mu, channel_width_hz per "
                           "channel")
    line.add_argument("--cube", default=None, type=output_file(".fits", ".fit", ".fts", what="--cube"),
                      help="write the lensed cube to this FITS file (RA/Dec/FREQ WCS; Jy/pixel, or Jy/beam with "
                           "--beam)")
    line.add_argument("--channel-kms", type=float, default=10.0, help="channel width, km/s (source frame; default 10)")
    line.add_argument("--beam", default=None, metavar="BMAJ[,BMIN[,BPA]]",
                      help="convolve the cube with this Gaussian beam: FWHM arcsec (BMIN = BMAJ unless given), BPA "
                           "deg East of North")
    line.add_argument("--log-mstar", type=float, default=None,
                      help="log10 stellar mass (Msun): the flat rotation speed from the Lelli et al. 2019 baryonic "
                           "Tully-Fisher relation (M_b = M* + 1.33 M_HI)")
    line.add_argument("--vflat", type=float, default=None, help="flat rotation speed, km/s (instead of --log-mstar)")
    line.add_argument("--sigma-v", type=float, default=None,
                      help="HI velocity dispersion, km/s (default 11.7, Mogotsi et al. 2016)")
    line.add_argument("--curve", choices=("arctan", "polyex"), default="arctan", help="rotation curve (default arctan)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _beam(text):
    """``--beam BMAJ[,BMIN[,BPA]]`` as (BMAJ, BMIN, BPA) [arcsec, arcsec, deg]."""
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise InputError(f"--beam must be BMAJ[,BMIN[,BPA]] in arcsec (and deg), got {text!r}") from None
    if not 1 <= len(vals) <= 3 or not all(math.isfinite(v) for v in vals):
        raise InputError(f"--beam must be one to three finite numbers BMAJ[,BMIN[,BPA]], got {text!r}")
    bmaj = in_range("--beam BMAJ", vals[0], 0.0, None, lo_open=True, unit="arcsec")
    bmin = in_range("--beam BMIN", vals[1] if len(vals) > 1 else bmaj, 0.0, bmaj, lo_open=True,
                    unit="arcsec (at most BMAJ)")
    return bmaj, bmin, vals[2] if len(vals) > 2 else 0.0


def run(args) -> int:
    """Execute ``hilens magnify``."""
    from ..raytrace import GridSettings
    from ..validate import LOG_MHI_RANGE, source_redshift
    from ..workflows.magnify import magnify_at

    in_range("--source-ra", args.source_ra, -360, 360, unit="deg")
    in_range("--source-dec", args.source_dec, -90, 90, unit="deg")
    source_redshift("--z", args.z)
    in_range("--log-mhi", args.log_mhi, *LOG_MHI_RANGE, unit="(log10 Msun)")
    in_range("--inc", args.inc, 0.0, 90.0, unit="deg")
    if args.pixel is not None:
        in_range("--pixel", args.pixel, 0.0, GridSettings.coarse_pixel_arcsec, lo_open=True, unit="arcsec (at most "
                 "the image-search cell)")
    if args.search is not None:
        in_range("--search", args.search, 0.0, None, lo_open=True, unit="arcsec")
    kw = {}
    if args.pixel is not None:
        kw["pixel_arcsec"] = args.pixel
    if args.supersample is not None:
        kw["supersample"] = args.supersample
    if args.search is not None:
        kw["search_half_size_arcsec"] = args.search
    settings = GridSettings(**kw)
    line = None
    if args.spectrum or args.cube:
        from ..workflows.magnify import LineSettings

        if args.beam and not args.cube:
            raise InputError("--beam convolves the cube: give --cube")
        kw = {} if args.sigma_v is None else {"sigma_kms": args.sigma_v}
        line = LineSettings(log_mstar=args.log_mstar, v_flat_kms=args.vflat, curve=args.curve,
                            channel_kms=args.channel_kms, **kw)  # checks the kinematics before any tracing
    elif args.beam or args.log_mstar is not None or args.vflat is not None:
        raise InputError("--beam, --log-mstar and --vflat describe the line: give --spectrum and/or --cube")
    beam = _beam(args.beam) if args.beam else None
    out = magnify_at(args.lens, args.source_ra, args.source_dec, args.z, args.log_mhi, args.inc, args.pa, args.rc,
                     z_lens=args.z_lens, settings=settings, image=args.image, spectrum=args.spectrum,
                     cube=args.cube, line=line, beam_arcsec=beam)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"lens            {out['lens']} (z_lens = {out['z_lens']})")
        print(f"source          RA {args.source_ra:.6f}  Dec {args.source_dec:.6f}  z = {args.z}")
        print(f"HI disk         log M_HI = {args.log_mhi}  r_d = {out['r_d_kpc']:.2f} kpc  i = {args.inc} deg  "
              f"PA = {args.pa} deg E of N  R_c = {args.rc:.3f}")
        print(f"mu_HI           {out['mu']:.4f}")
        print(f"S_HI            {out['flux_jyhz']:.4f} Jy Hz")
        print(f"rays            {out['n_rays']} on {out['n_pixels']} pixels of {settings.pixel_arcsec} arcsec")
        if args.image:
            print(f"image           {args.image}")
        if "line" in out:
            ln = out["line"]
            k = ln["kinematics"]
            print(f"line            V_flat = {k['v_flat_kms']:.1f} km/s, sigma = {k['sigma_kms']:.1f} km/s, "
                  f"{ln['n_channels']} channels of {ln['channel_kms']:g} km/s; mu(line) = {ln['mu_line']:.4f}")
            for nm in ("intrinsic", "lensed"):
                st = ln[nm]
                print(f"  {nm:13} W50 = {st['w50_kms']:.1f} km/s  W20 = {st['w20_kms']:.1f} km/s  "
                      f"centroid = {st['centroid_kms']:+.1f} km/s  peak asymmetry = {st['peak_asymmetry']:.3f}")
            for what in ("spectrum", "cube"):
                if ln[what]:
                    print(f"{what:15} {ln[what]}")
    return 0
