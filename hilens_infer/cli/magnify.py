"""``hilens magnify``: the lensed image, mu_HI and flux of one HI disk behind a lens model."""
from __future__ import annotations

from ._paths import output_file

import json
import math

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
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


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
    out = magnify_at(args.lens, args.source_ra, args.source_dec, args.z, args.log_mhi, args.inc, args.pa, args.rc,
                     z_lens=args.z_lens, settings=settings, image=args.image)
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
    return 0
