"""``hilens lens``: list the lens catalogue; inspect, check (multiple images), export and plot lens models.

Examples::

    hilens lens list                                   # every descriptor of models/lenses, with its figures
    hilens lens list --cluster abells1063 --json
    hilens lens info ../shared/data/hff_lenstool/abell370/cats_v4/best.par
    hilens lens info best.par#17                       # MCMC realisation 17 (0-based row of bayes.dat)
    hilens lens check-images best.par mul_a370_specMosaic.cat --z-from chires.dat --json
    hilens lens check-images @abells1063                # every model of the cluster on one common image set
    hilens lens check-images abell370-williams-v4 --images abell370-cats-v4 --json
    hilens lens export abell2744/cats/best.par --pixel 0.2 --size 300 --out maps/ \
        --cluster abell2744 --team cats --version v4 --z-magnif 1,2,4,9
    hilens lens export abell370/cats_v4/best.par --z-source 2 --pixel 0.2 --size 300 --out maps/
    hilens lens plot abell370/cats_v4/best.par --z 0.725 --catalogue mul_a370_specMosaic.cat --out a370.png

``export`` writes any model (Lenstool ``best.par`` or ``best.par#K``, an analytic spec, an HFF
map pair) as HFF-convention FITS maps (:func:`export_lens_maps`); ``plot`` draws critical curves
and caustics with observed and predicted multiple images (:func:`lens_figure`).

``list`` prints the lens catalogue (:func:`lens_list_rows`): one descriptor per model in
``models/lenses`` (:mod:`hilens_infer.lens.registry`) with its cluster, team, method, version, z_lens,
whether its data files are present under the shared data directory, its image catalogue, its MCMC
realisations and its validation figures. Every ``MODEL`` argument also takes such a name
(``abell370-cats-v4``, ``abell370-cats-v4#1``).

``check-images`` prints per system ``id``, ``z``, ``n_images``, ``rms_source_arcsec`` (rms distance
of the images' sources to their barycentre) and ``rms_image_arcsec`` (rms distance between the
observed images and the predicted images of that barycentre), as Lenstool's ``chires.dat``
(``rmss``, ``rmsi``; see :mod:`hilens_infer.lens.lenstool`). The model's own cosmology is used,
to compare with Lenstool. Given ``@CLUSTER``, a model that is not a Lenstool model, ``--images`` or no
catalogue, it scores the model(s) on one common image set instead (:mod:`hilens_infer.images.scoring`,
:func:`run_score_images`): one table per cluster with n systems/images, images outside the footprint,
source- and image-plane rms, images not reproduced, chi2_pos at a stated sigma and the image-based weights.

Wiring: the main CLI calls :func:`register` with its ``add_subparsers()`` object; each
sub-command stores its function in ``args.func`` (exit code 0).
"""
from __future__ import annotations

from ._paths import output_dir, output_file

import argparse
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

from ..cosmology import Cosmology
from ..errors import InputError
from ..lens.lenstool import check_images, load_lens_model, read_chires, read_image_catalogue, redshifts_from_chires


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``lens list``, ``info``, ``check-images``, ``export`` and ``plot`` to an argparse ``subparsers`` object.

    Returns the group parser.
    """
    p = subparsers.add_parser("lens", help="inspect, check, export and plot lens models",
                              description="Inspect Lenstool lens models (best.par, best.par#K for realisation K), "
                                          "check them on multiple images, export any lens model as HFF-format "
                                          "maps and plot its critical curves.")
    sub = p.add_subparsers(dest="lens_command", metavar="SUBCOMMAND")

    pl = sub.add_parser("list", help="the lens catalogue: every team's model (models/lenses), with its figures",
                        description="List the lens descriptors of models/lenses: name (usable wherever a lens "
                                    "model is accepted; @CLUSTER for all of a cluster), cluster, team, method, "
                                    "version, z_lens, whether the data files are present under the shared data "
                                    "directory (HILENS_SHARED_DATA, else ../shared/data), the image catalogue, "
                                    "the MCMC realisations and the validation figures.")
    pl.add_argument("--cluster", default=None, help="only the models of this cluster (e.g. abells1063)")
    pl.add_argument("--json", action="store_true", help="print a JSON list of records")
    pl.set_defaults(func=run_list)

    pi = sub.add_parser("info", help="cluster, reference point, potentials, cosmology, realisations",
                        description="Describe a Lenstool model: reference point, potentials by kind and lens "
                                    "plane, cosmology, optimised system redshifts, MCMC realisations available.")
    pi.add_argument("model", metavar="MODEL", help="Lenstool best.par, or best.par#K for MCMC realisation K, or a "
                                                   "Lenstool lens-catalogue name (NAME or NAME#K)")
    pi.add_argument("--json", action="store_true", help="print the description as JSON")
    pi.set_defaults(func=run_info)

    pc = sub.add_parser("check-images", help="source- and image-plane rms of each multiple-image system; "
                                             "every model of a cluster on one common image set",
                        description="Map each observed image to the source plane, take the barycentre of each "
                                    "system, solve for the images of that barycentre, and report the rms in "
                                    "both planes. A Lenstool MODEL with a CATALOGUE reproduces Lenstool's "
                                    "chires.dat (rmss/rmsi) and Chi2pos. @CLUSTER (every lens descriptor of the "
                                    "cluster), a deflection-map or analytic MODEL, --images, or no CATALOGUE "
                                    "scores the model(s) on one common image set (the spectroscopic systems of "
                                    "a named catalogue, inside every model's footprint; hilens_infer.images."
                                    "scoring): one table with n systems/images, source- and image-plane rms, "
                                    "images not reproduced, chi2_pos and the image-based team weights.")
    pc.add_argument("model", metavar="MODEL", help="Lenstool best.par[#K], a lens-catalogue name (NAME or NAME#K), "
                                                   "X.fits,Y.fits (with --z-lens), an analytic spec, or @CLUSTER")
    pc.add_argument("catalogue", metavar="CATALOGUE", nargs="?", default=None,
                    help="multiple-image catalogue (id RA Dec a b theta z mag); optional: default the common "
                         "image set of the model's cluster")
    pc.add_argument("--images", metavar="CAT", default=None,
                    help="common image set: a lens-descriptor name (its image catalogue, e.g. "
                         "abells1063-caminha2016) or a catalogue file; default per cluster: "
                         + ", ".join(f"{k}: {v}" for k, v in sorted(_default_image_sets().items())))
    pc.add_argument("--z-from", metavar="CHIRES", default=None,
                    help="take system redshifts from Lenstool's chires.dat (includes optimised ones; Lenstool mode)")
    pc.add_argument("--barycentre", choices=("magnification", "mean"), default="magnification",
                    help="source-plane barycentre: |mu|-weighted (2017 CATS Lenstool builds, default) or plain mean")
    pc.add_argument("--sigma-pos", metavar="ARCSEC|catalogue", default=None,
                    help="positional error of chi2_pos (Lenstool's Chi2pos): ARCSEC for every image, or "
                         "'catalogue' for sqrt(a b) of each image (forme -10); default: the image block "
                         "(forme, sigposArcsec) of --setup, of the model, else of bestopt.par beside it; "
                         "scoring a common set: ARCSEC, default 0.5")
    pc.add_argument("--setup", metavar="PAR", default=None,
                    help="Lenstool .par whose image block sets the positional errors (the optimisation set-up)")
    pc.add_argument("--match-radius", type=float, default=None, metavar="ARCSEC",
                    help="common set: an observed image is reproduced when a predicted image lies within this "
                         "distance (default 3)")
    pc.add_argument("--pixel", type=float, default=0.25, metavar="ARCSEC",
                    help="common set: lattice step of the image search (default 0.25)")
    pc.add_argument("--cosmology", choices=("model", "planck15"), default="model",
                    help="common set: distances of each model's own cosmology (a Lenstool file's, else flat "
                         "LCDM Om=0.3, H0=70 as the HFF map teams; default) or Planck 2015 for all")
    pc.add_argument("--z-lens", type=float, default=None, metavar="Z", help="lens redshift (HFF map pairs)")
    pc.add_argument("--json", action="store_true", help="print the result as JSON")
    pc.set_defaults(func=run_check_images)

    pe = sub.add_parser(
        "export", help="write a lens model as HFF-format FITS maps (deflection, kappa, gamma, magnification)",
        description="Evaluate a lens model on a North-up TAN grid and write HFF-convention FITS maps: "
                    "x/y-arcsec-deflect (deflection along the pixel axes, +x West, +y North, arcsec, "
                    "D_LS/D_S = 1, source = image - deflection), kappa, gamma, gamma1, gamma2 (D_LS/D_S = 1) "
                    "and zNN-magnif (signed magnification for sources at z = NN). A model with several "
                    "lens planes (e.g. Abell 370 CATS v4) has no single D_LS/D_S = 1 map: it needs "
                    "--z-source Z, and the deflection written is then the effective deflection "
                    "(theta - beta(Z)) / (D_LS/D_S)(z_main, Z), rescaled to D_LS/D_S = 1 of the main "
                    "plane, exact for sources at Z only (recorded in the FITS headers: MULTIPL, ZSEFF, "
                    "ZMAIN, EFFMAIN); its magnification maps come from the full multi-plane Jacobian "
                    "at each --z-magnif redshift.")
    pe.add_argument("model", metavar="MODEL",
                    help="Lenstool best.par or best.par#K, an analytic spec (sis:theta_e=30,ra=..,dec=..,z=..) "
                         "or an HFF map pair X.fits,Y.fits (with --z-lens)")
    pe.add_argument("--pixel", type=float, required=True, metavar="ARCSEC", help="pixel size, arcsec")
    pe.add_argument("--size", required=True, metavar="ARCSEC[,ARCSEC]",
                    help="field size, arcsec (square, or 'x,y'); pixels = round(size / pixel)")
    pe.add_argument("--out", required=True, metavar="DIR", type=output_dir(), help="output directory (created if needed)")
    pe.add_argument("--centre", "--center", default=None, metavar="RA,DEC",
                    help="grid centre (RA, Dec in deg; default: the model's reference point)")
    pe.add_argument("--z-magnif", default="1,2,4,9", metavar="Z[,Z...]",
                    help="source redshifts of the magnification maps (default 1,2,4,9 as the HFF release; "
                         "'none' for none)")
    pe.add_argument("--z-source", type=float, default=None, metavar="Z",
                    help="multi-plane models only (required there): source redshift of the effective deflection")
    pe.add_argument("--z-lens", type=float, default=None, metavar="Z",
                    help="lens redshift (required for HFF maps; checked against Lenstool models)")
    pe.add_argument("--cosmology", choices=("model", "planck15"), default="model",
                    help="cosmology of D_LS/D_S for the magnification maps and multi-plane distance ratios: "
                         "the model's own (Lenstool's cosmologie block; default) or Planck 2015 (also the "
                         "fallback for models without one)")
    pe.add_argument("--cluster", default=None, help="HFF file names: cluster (with --team and --version)")
    pe.add_argument("--team", default=None, help="HFF file names: team")
    pe.add_argument("--version", dest="model_version", default=None, help="HFF file names: model version")
    pe.add_argument("--prefix", default=None,
                    help="file names <prefix>_<product>.fits (default: from the model name) when no "
                         "--cluster/--team/--version")
    pe.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                    help="on-disk data type (default float32, as the HFF release)")
    pe.add_argument("--pixels-deflect", action="store_true", help="also write x-/y-pixels-deflect")
    pe.add_argument("--overwrite", action="store_true", help="replace existing files")
    pe.add_argument("--json", action="store_true", help="print what was written as JSON")
    pe.set_defaults(func=run_export)

    pp = sub.add_parser(
        "plot", help="critical curves, caustics and multiple images at a source redshift (PNG/PDF)",
        description="Draw the critical curves (image plane) and caustics (source plane) of a lens model for "
                    "sources at --z over the HST field (default: the model's champ block, else +-80 "
                    "arcsec), with the catalogue's images of the systems at about that redshift "
                    "(|z - z_sys| < 0.05, or all with --all-systems; circles) and the model's predicted "
                    "images of each such system's source-plane barycentre (crosses).")
    pp.add_argument("model", metavar="MODEL", help="Lenstool best.par or best.par#K, analytic spec, or X.fits,Y.fits")
    pp.add_argument("--z", type=float, required=True, help="source redshift of the critical curves")
    pp.add_argument("--out", required=True, metavar="FILE", type=output_file(), help="output figure (.png, .pdf, ...)")
    pp.add_argument("--catalogue", "--catalog", default=None, metavar="CAT",
                    help="multiple-image catalogue (id RA Dec a b theta z mag)")
    pp.add_argument("--region", default=None, metavar="XMIN,XMAX,YMIN,YMAX",
                    help="field in arcsec offsets (x East, y North) of the model frame; write it with '=' "
                         "when it starts with a minus sign: --region=-60,65,-50,80")
    pp.add_argument("--pixel", type=float, default=0.5, metavar="ARCSEC",
                    help="grid step of the critical-curve and image search, arcsec (default 0.5)")
    pp.add_argument("--all-systems", action="store_true", help="mark every system, whatever its redshift")
    pp.add_argument("--z-lens", type=float, default=None, metavar="Z", help="lens redshift (HFF maps)")
    pp.add_argument("--cosmology", choices=("model", "planck15"), default="model",
                    help="cosmology of the ray tracing: the model's own (default) or Planck 2015")
    pp.add_argument("--dpi", type=int, default=130, help="resolution of raster output")
    pp.set_defaults(func=run_plot)

    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])
    return p


# =============================================================================================
# shared helpers
# =============================================================================================
def _floats(text: str, what: str, n: int | None = None) -> list:
    try:
        vals = [float(t) for t in str(text).replace(" ", "").split(",") if t != ""]
    except ValueError:
        raise InputError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise InputError(f"{what}: expected {n} comma-separated numbers, got {text!r}")
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"{what}: expected finite numbers, got {text!r}")
    return vals


def resolve_cosmology(model, choice: str = "model") -> Cosmology:
    """``"model"``: the model's own cosmology (Lenstool's ``cosmologie`` block), else Planck 2015;
    ``"planck15"``: Planck 2015 (METHOD.md)."""
    if choice == "planck15":
        return Cosmology.planck15()
    if choice != "model":
        raise InputError(f"cosmology must be 'model' or 'planck15', got {choice!r}")
    return getattr(model, "cosmology", None) or Cosmology.planck15()


def _n_planes(model) -> int:
    return len(getattr(model, "planes", ()) or ()) or 1


def _multiplane_error(model) -> InputError:
    zs = ", ".join(f"{z:g}" for z in getattr(model, "z_planes", []))
    return InputError(
        f"{model.name} has {_n_planes(model)} lens planes (z = {zs}): a multi-plane model has no single "
        f"D_LS/D_S = 1 deflection map; give --z-source Z to export the effective deflection for sources at "
        f"Z, (theta - beta(Z)) / (D_LS/D_S)(z_main, Z), rescaled to D_LS/D_S = 1 of the main plane "
        f"(z = {model.z_lens:g}); it is exact for sources at Z only")


def _safe_prefix(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip("_") or "model"


# =============================================================================================
# export
# =============================================================================================
def export_lens_maps(model, out_dir, pixel_arcsec: float, size_arcsec, *, centre=None, z_magnif=(1, 2, 4, 9),
                     z_source: float | None = None, cosmology: Cosmology | None = None, prefix: str | None = None,
                     cluster: str | None = None, team: str | None = None, version: str | None = None,
                     dtype: str = "float32", pixels_deflect: bool = False, overwrite: bool = False,
                     source: str | None = None) -> dict:
    """Write a lens model as HFF-convention FITS maps (``hlsp_frontier_model_...`` or ``<prefix>_...``).

    Products: ``x-/y-arcsec-deflect`` (arcsec along the pixel axes, +x West, +y North,
    D_LS/D_S = 1; with ``pixels_deflect`` also ``x-/y-pixels-deflect``), ``kappa``, ``gamma``,
    ``gamma1``, ``gamma2`` (D_LS/D_S = 1, from second-order finite differences of the written
    deflection, see :func:`~hilens_infer.lens.deflection_map.write_hff_maps`) and one ``zNN-magnif``
    per redshift of ``z_magnif``: mu = 1/((1 - e kappa)^2 - e^2 gamma^2), e = D_LS/D_S in
    ``cosmology`` (Bartelmann & Schneider 2001, Sect. 3.1). Grid: ``pixel_arcsec``, ``size_arcsec``
    (scalar or (x, y)), North-up TAN centred on ``centre`` (RA, Dec deg; default the model frame).

    Multi-plane models (``len(model.planes) > 1``) need ``z_source``: the deflection written is
    the effective deflection (theta - beta(z_source)) / (D_LS/D_S)(z_main, z_source)
    (:class:`~hilens_infer.lens.deflection_map.EffectiveDeflectionLens`), scaled to D_LS/D_S = 1 of
    the main plane, exact for sources at ``z_source`` only; each ``zNN-magnif`` is computed from
    the effective deflection *at that redshift* with the full Jacobian determinant (the
    multi-plane Jacobian is not symmetric), so the magnification maps are exact multi-plane
    magnifications. The headers record it (``MULTIPL``, ``ZSEFF``, ``ZMAIN``, ``EFFMAIN``,
    ``ZPLANES``, ``COSMO`` and COMMENT lines). ``cosmology`` defaults to the model's own, else Planck 2015.

    Returns a dict: ``files`` {product: Path}, ``nx``, ``ny``, ``pixel_arcsec``, ``multiplane``,
    ``z_source``, ``cosmology``.
    """
    from .. import __version__
    from ..lens.deflection_map import EffectiveDeflectionLens, write_hff_maps

    cosmo = cosmology or resolve_cosmology(model, "model")
    zm = [] if z_magnif is None else [float(z) for z in z_magnif]
    for z in zm:
        if not z > model.z_lens:
            raise InputError(f"--z-magnif {z:g}: magnification maps need sources behind the lens "
                             f"(z > z_lens = {model.z_lens:g})")
    if not (cluster and team and version) and not prefix:
        prefix = _safe_prefix(getattr(model, "name", "model"))
    if centre is not None and not hasattr(centre, "ra0_deg"):
        ra_c, dec_c = (float(v) for v in centre)
        if not (0.0 <= ra_c < 360.0 and -90.0 <= dec_c <= 90.0):
            raise InputError(f"--centre must be RA in [0, 360) and Dec in [-90, 90] deg, got {ra_c}, {dec_c}")
        centre = (ra_c, dec_c)
    products = ["x-arcsec-deflect", "y-arcsec-deflect"]
    if pixels_deflect:
        products += ["x-pixels-deflect", "y-pixels-deflect"]
    products += ["kappa", "gamma", "gamma1", "gamma2"]
    common = dict(prefix=prefix, pixel_arcsec=pixel_arcsec, size_arcsec=size_arcsec, centre=centre,
                  cluster=cluster, team=team, version=version, dtype=dtype, overwrite=overwrite, cosmology=cosmo)
    base_cards = [("HLSOURCE", str(source or getattr(model, "name", ""))[:68]),   # the model exported
                  ("COSMO", cosmo.name[:68])]                                      # cosmology of D_LS/D_S
    multi = _n_planes(model) > 1
    files = {}
    if not multi:
        if z_source is not None:
            print(f"note: {model.name} is a single-plane model: its D_LS/D_S = 1 map does not depend on the source "
                  f"redshift; --z-source {z_source:g} is not used", file=sys.stderr)
        files.update(write_hff_maps(model, out_dir, products=products, z_magnif=zm, header_cards=base_cards,
                                    **common))
        zs_used = None
    else:
        if z_source is None:
            raise _multiplane_error(model)
        zp = ",".join(f"{z:g}" for z in model.z_planes)

        def cards(z):
            eff = float(cosmo.lens_efficiency(model.z_lens, z))
            return base_cards + [
                ("MULTIPL", True, "multi-plane model: effective deflection"),
                ("ZSEFF", float(z), "source z of the effective deflection"),
                ("ZMAIN", float(model.z_lens), "main plane z: D_LS/D_S = 1 refers to it"),
                ("EFFMAIN", eff, "(D_LS/D_S)(ZMAIN, ZSEFF) used to rescale"),
                ("ZPLANES", zp[:68], "lens-plane redshifts"),
                ("COMMENT", f"Multi-plane model, planes at z = {zp}: no single D_LS/D_S=1 map."[:72]),
                ("COMMENT", "Effective deflection (theta - beta(z_s)) / (D_LS/D_S)(z_main, z_s),"),
                ("COMMENT", f"z_s = ZSEFF = {z:g}, rescaled to D_LS/D_S = 1 of the main plane ZMAIN."[:72]),
                ("COMMENT", "Exact for sources at ZSEFF only; approximate at other redshifts."),
                ("COMMENT", "zNN-magnif: full multi-plane Jacobian determinant at ZSOURCE = ZSEFF."),
            ]

        # the magnification at z_source comes with the same evaluation; each other z needs its own
        same = [z for z in zm if z == float(z_source)]
        eff_lens = EffectiveDeflectionLens(model, z_source, cosmo)
        files.update(write_hff_maps(eff_lens, out_dir, products=products, z_magnif=same or None,
                                    magnification="determinant", header_cards=cards(float(z_source)), **common))
        for z in zm:
            if z in same:
                continue
            files.update(write_hff_maps(EffectiveDeflectionLens(model, z, cosmo), out_dir, products=(),
                                        z_magnif=[z], magnification="determinant", header_cards=cards(z), **common))
        zs_used = float(z_source)
    any_file = next(iter(files.values()))
    from astropy.io import fits

    with fits.open(any_file) as h:
        ny, nx = h[0].data.shape
    return {"files": files, "nx": int(nx), "ny": int(ny), "pixel_arcsec": float(pixel_arcsec), "multiplane": multi,
            "z_source": zs_used, "cosmology": cosmo.name, "version": __version__}


def run_export(args) -> int:
    """``hilens lens export MODEL --pixel P --size S --out DIR``."""
    from ..lens.registry import load_lens

    model = load_lens(args.model, args.z_lens)
    size = _floats(args.size, "--size")
    if len(size) not in (1, 2):
        raise InputError(f"--size: expected one or two numbers (arcsec), got {args.size!r}")
    centre = _floats(args.centre, "--centre", 2) if args.centre else None
    zm = [] if str(args.z_magnif).strip().lower() in ("", "none") else _floats(args.z_magnif, "--z-magnif")
    cosmo = resolve_cosmology(model, args.cosmology)
    res = export_lens_maps(model, args.out, args.pixel, size[0] if len(size) == 1 else tuple(size), centre=centre,
                           z_magnif=zm, z_source=args.z_source, cosmology=cosmo, prefix=args.prefix,
                           cluster=args.cluster, team=args.team, version=args.model_version, dtype=args.dtype,
                           pixels_deflect=args.pixels_deflect, overwrite=args.overwrite, source=args.model)
    if args.json:
        json.dump({k: ({p: str(f) for p, f in v.items()} if k == "files" else v) for k, v in res.items()},
                  sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    what = (f"effective deflection for z_s = {res['z_source']:g} (multi-plane model)" if res["multiplane"]
            else "deflection (D_LS/D_S = 1)")
    print(f"# {model.name}: {res['nx']} x {res['ny']} pixels of {res['pixel_arcsec']:g} arcsec, {what}, "
          f"cosmology {res['cosmology']}")
    for prod, f in res["files"].items():
        print(f"{prod:20s} {f}")
    return 0


# =============================================================================================
# figures
# =============================================================================================
def default_region(model, half_width_arcsec: float = 80.0) -> tuple:
    """(xmin, xmax, ymin, ymax) arcsec (x East, y North) of the model's ``champ`` block, else +-80".

    Lenstool's ``champ`` gives ``xmin xmax ymin ymax`` in its own coordinates (+x West), or
    ``dmax`` (half width); the East axis is x_internal = -x_lenstool (to < 0.01" over an HST field).
    """
    meta = getattr(model, "metadata", None) or {}
    ch = (meta.get("other_blocks") or {}).get("champ")
    if ch:
        d = ch[0]
        try:
            if all(k in d for k in ("xmin", "xmax", "ymin", "ymax")):
                xmin, xmax, ymin, ymax = (float(str(d[k]).split()[0]) for k in ("xmin", "xmax", "ymin", "ymax"))
                if xmin < xmax and ymin < ymax:
                    return (-xmax, -xmin, ymin, ymax)
            if "dmax" in d:
                r = float(str(d["dmax"]).split()[0])
                if r > 0:
                    return (-r, r, -r, r)
        except ValueError:
            pass
    h = float(half_width_arcsec)
    return (-h, h, -h, h)


class _BucketedLens:
    """A view of a lens model whose concrete ``source_positions`` calls are padded to power-of-two sizes.

    The model's jitted kernels compile once per input shape; callers that trace many arrays of
    different lengths (one per critical-curve polyline in ``plots.critical_curves``) would pay one
    compilation each. Padding 1-D concrete inputs to 2^k points (>= 256) caps that at a few
    compilations; traced inputs (inside jit/vmap) pass through unchanged. Results are identical.
    """

    def __init__(self, model):
        self._model = model
        self.name = model.name
        self.z_lens = model.z_lens
        self.frame = model.frame

    def __getattr__(self, item):
        return getattr(self._model, item)

    def deflection_arcsec(self, x_arcsec, y_arcsec):
        return self._model.deflection_arcsec(x_arcsec, y_arcsec)

    def footprint(self):
        return self._model.footprint()

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        import jax
        import jax.numpy as jnp

        if isinstance(x_arcsec, jax.core.Tracer) or isinstance(y_arcsec, jax.core.Tracer):
            return self._model.source_positions(x_arcsec, y_arcsec, z_source, cosmology)
        x = np.asarray(x_arcsec, dtype=float)
        y = np.asarray(y_arcsec, dtype=float)
        if x.ndim != 1 or x.shape != y.shape or x.size == 0:
            return self._model.source_positions(x_arcsec, y_arcsec, z_source, cosmology)
        n = x.size
        m = max(256, 1 << (n - 1).bit_length())
        xp = np.concatenate([x, np.full(m - n, x[-1])])
        yp = np.concatenate([y, np.full(m - n, y[-1])])
        bx, by = self._model.source_positions(jnp.asarray(xp), jnp.asarray(yp), z_source, cosmology)
        return bx[:n], by[:n]


def _system_redshift(model, label: str, images) -> float:
    root = images[0].system_root
    sysz = getattr(model, "system_redshifts", {}) or {}
    if root in sysz:
        return float(sysz[root])
    if label in sysz:
        return float(sysz[label])
    return float(images[0].z)


def select_systems(model, catalogue, z_source: float, dz: float = 0.05, all_systems: bool = False):
    """The catalogue's systems to mark at ``z_source``: ([(label, z_sys, images)], [(label, reason)]).

    z_sys is the model's optimised redshift of the system (``z_m_limit``), else the catalogue's;
    kept when |z_sys - z_source| < ``dz`` (all with ``all_systems``); systems not behind the lens
    are returned as skipped.
    """
    cat = catalogue if hasattr(catalogue, "systems") else read_image_catalogue(catalogue)
    keep, skipped = [], []
    for label, ims in cat.systems().items():
        zs = _system_redshift(model, label, ims)
        if not all_systems and not abs(zs - float(z_source)) < dz:
            continue
        if not zs > model.z_lens:
            skipped.append((label, f"z = {zs:g} is not behind the lens"))
            continue
        keep.append((label, zs, ims))
    return keep, skipped


def lens_figure(model, z_source: float, *, catalogue=None, region=None, pixel_arcsec: float = 0.5,
                all_systems: bool = False, dz: float = 0.05, cosmology: Cosmology | None = None,
                title: str | None = None):
    """Critical curves / caustics at ``z_source`` with observed and predicted multiple images.

    ``catalogue``: an :class:`~hilens_infer.lens.ImageCatalogue` or a path; the systems
    with |z_sys - z_source| < ``dz`` (all with ``all_systems``) are marked: observed images (model
    frame offsets of their RA/Dec) and the images predicted by the model for the |mu|-weighted
    barycentre of their sources (as Lenstool, ``check_images``), found with
    :func:`hilens_infer.raytrace.find_images` over ``region`` at the system's own redshift
    (z_sys: the model's optimised value, else the catalogue's). ``region``: (xmin, xmax, ymin,
    ymax) arcsec, default :func:`default_region`. The critical curves come from
    :func:`hilens_infer.plots.plot_critical_curves` (autodiff of ``source_positions``, so
    multi-plane models work). ``cosmology``: of the ray tracing (default the model's own, else Planck 2015).

    Returns ``(fig, info)``; ``info`` has ``region``, ``critical_curves`` (list of (n, 2) arrays,
    arcsec), ``systems`` (per marked system: ``id``, ``z``, ``observed`` (n, 2), ``magnification``
    (signed, at the observed images), ``predicted`` (m, 2)) and ``skipped`` [(id, reason)].
    """
    import jax.numpy as jnp

    from ..plots import plot_critical_curves
    from ..raytrace import find_images, point_magnification

    cosmo = cosmology or resolve_cosmology(model, "model")
    z_source = float(z_source)
    if not z_source > model.z_lens:
        raise InputError(f"--z {z_source:g} must be larger than the lens redshift {model.z_lens:g}")
    region = tuple(float(v) for v in (region if region is not None else default_region(model)))
    if len(region) != 4 or not (region[0] < region[1] and region[2] < region[3]):
        raise InputError(f"region must be xmin,xmax,ymin,ymax with xmin < xmax and ymin < ymax, got {region}")
    if not (pixel_arcsec > 0):
        raise InputError(f"--pixel must be > 0 arcsec, got {pixel_arcsec}")
    systems = []
    skipped = []
    if catalogue is not None:
        chosen, skipped = select_systems(model, catalogue, z_source, dz, all_systems)
        for label, zs, ims in chosen:
            ox, oy = model.frame.to_offsets(np.array([im.ra_deg for im in ims]), np.array([im.dec_deg for im in ims]))
            obs = np.stack([np.asarray(ox, dtype=float), np.asarray(oy, dtype=float)], axis=1)
            bx, by = (np.asarray(v) for v in model.source_positions(jnp.asarray(obs[:, 0]), jnp.asarray(obs[:, 1]),
                                                                   zs, cosmo))
            mu = np.asarray(point_magnification(model, obs[:, 0], obs[:, 1], zs, cosmo))
            w = np.abs(mu)
            if not (np.all(np.isfinite(w)) and w.sum() > 0):
                w = np.ones_like(w)
            bcx, bcy = float(np.sum(w * bx) / w.sum()), float(np.sum(w * by) / w.sum())
            pred = find_images(model, bcx, bcy, zs, cosmo, region=region, pixel_arcsec=pixel_arcsec)
            systems.append({"id": label, "z": zs, "observed": obs, "magnification": mu, "predicted": pred,
                            "barycentre": (bcx, bcy)})
    observed = np.concatenate([s["observed"] for s in systems]) if systems else None
    predicted = (np.concatenate([s["predicted"] for s in systems if len(s["predicted"])] or [np.zeros((0, 2))])
                 if systems else None)
    fig = plot_critical_curves(_BucketedLens(model), z_source, region, pixel_arcsec, observed=observed,
                               predicted=predicted,
                               cosmology=cosmo, title=title or f"{model.name}: z_s = {z_source:g}")
    a1 = fig.axes[0]
    crit = [np.asarray(ln.get_xydata()) for ln in a1.lines if ln.get_color() == "crimson"]
    for s in systems:
        c = s["observed"].mean(axis=0)
        a1.annotate(s["id"], (c[0], c[1]), fontsize=7, color="k", xytext=(4, 4), textcoords="offset points")
    return fig, {"region": region, "critical_curves": crit, "systems": systems, "skipped": skipped,
                 "cosmology": cosmo.name}


def run_plot(args) -> int:
    """``hilens lens plot MODEL --z Z --out FILE``."""
    import matplotlib.pyplot as plt

    from ..lens.registry import load_lens

    model = load_lens(args.model, args.z_lens)
    region = _floats(args.region, "--region", 4) if args.region else None
    cosmo = resolve_cosmology(model, args.cosmology)
    fig, info = lens_figure(model, args.z, catalogue=args.catalogue, region=region, pixel_arcsec=args.pixel,
                            all_systems=args.all_systems, cosmology=cosmo)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=args.dpi)
    plt.close(fig)
    r = info["region"]
    print(f"# {model.name}: z_s = {args.z:g}, region x [{r[0]:g}, {r[1]:g}], y [{r[2]:g}, {r[3]:g}] arcsec, "
          f"{len(info['critical_curves'])} critical-curve segment(s), cosmology {info['cosmology']}")
    for s in info["systems"]:
        print(f"system {s['id']:>6} z = {s['z']:.4f}: {len(s['observed'])} observed, {len(s['predicted'])} "
              f"predicted image(s)")
    for i, why in info["skipped"]:
        print(f"# skipped {i}: {why}")
    print(f"wrote {out}")
    return 0


def lens_list_rows(cluster: str | None = None) -> list[dict]:
    """One record per lens descriptor of ``models/lenses`` (of ``cluster`` if given): the descriptor's
    :meth:`~hilens_infer.lens.registry.LensDescriptor.record` plus ``files_present`` (bool),
    ``missing_files`` (keys), ``images`` (path as written or None) and ``n_realisations`` (sample rows of the
    realisations file, None without one)."""
    from ..lens.registry import lens_catalogue, lens_clusters

    descs = lens_catalogue(cluster)
    if cluster is not None and not descs:
        raise InputError(f"--cluster {cluster!r}: no lens descriptor of that cluster; known clusters: "
                         f"{', '.join(lens_clusters()) or 'none'}")
    rows = []
    for d in descs:
        r = d.record()
        missing = d.missing_files()
        r.update({"files_present": not missing, "missing_files": missing, "images": d.files.get("images"),
                  "n_realisations": d.n_realisations() if "realisations" not in missing else None})
        rows.append(r)
    return rows


def _figures(validation: dict) -> str:
    return ", ".join(f"{k} {v:g}" if isinstance(v, (int, float)) else f"{k} {v}"
                     for k, v in validation.items() if k not in ("source", "note")) or "-"


def run_list(args) -> int:
    """``hilens lens list [--cluster C] [--json]``."""
    from ..sources import shared_data_dir

    rows = lens_list_rows(args.cluster)
    if args.json:
        json.dump(rows, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    cols = [("name", lambda r: r["name"]), ("cluster", lambda r: r["cluster"] or "-"),
            ("team", lambda r: r["team"] or "-"), ("method", lambda r: r["method"] or "-"),
            ("version", lambda r: r["version"] or "-"), ("z_lens", lambda r: f"{r['z_lens']:g}"),
            ("files", lambda r: "yes" if r["files_present"] else "NO: " + ",".join(r["missing_files"])),
            ("images", lambda r: Path(r["images"]).name if r["images"] else "-"),
            ("realisations", lambda r: "-" if r["n_realisations"] is None else str(r["n_realisations"])),
            ("validation", lambda r: _figures(r["validation"]))]
    table = [[f(r) for _, f in cols] for r in rows]
    widths = [max([len(h)] + [len(t[i]) for t in table]) for i, (h, _) in enumerate(cols)]
    print(f"# lens catalogue: {len(rows)} model(s); data files under {shared_data_dir()} (HILENS_SHARED_DATA)")
    print("  ".join(h.ljust(w) for (h, _), w in zip(cols, widths)).rstrip())
    for t in table:
        print("  ".join(v.ljust(w) for v, w in zip(t, widths)).rstrip())
    return 0


def _lenstool_model(spec: str):
    """``best.par[#K]``, or a lens-catalogue name (``NAME[#K]``) of a Lenstool model."""
    from ..lens.lenstool import LenstoolModel
    from ..lens.registry import load_lens

    if str(spec).split("#", 1)[0].strip().endswith(".par"):
        return load_lens_model(spec)
    if ".fits" in str(spec).lower() or "," in str(spec):
        raise InputError(f"{spec!r} looks like an HFF deflection-map pair, not a Lenstool model: this command "
                         f"reads Lenstool models (best.par[#K] or a Lenstool lens-catalogue name; "
                         f"'hilens lens list' shows them)")
    model = load_lens(spec)
    if not isinstance(model, LenstoolModel):
        raise InputError(f"{spec!r} is a {type(model).__name__}, not a Lenstool model (this command reads Lenstool "
                         f"models: best.par[#K] or a Lenstool lens-catalogue name)")
    return model


def run_info(args) -> int:
    """``hilens lens info MODEL``."""
    from ..lens.registry import lens_descriptor_record

    model = _lenstool_model(args.model)
    d = model.describe()
    d["realisation"] = model.metadata.get("realisation")
    d["lens_descriptor"] = lens_descriptor_record(model)
    if args.json:
        json.dump(d, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
        return 0
    c = d["cosmology"]
    lines = [
        f"model            {d['name']}  ({d['path']})",
        f"reference        RA {d['reference_ra_deg']:.6f} deg, Dec {d['reference_dec_deg']:.6f} deg",
        f"z_lens           {d['z_lens']:g}",
        f"potentials       {d['n_potentials']}: " + ", ".join(f"{n} x profil {k}" for k, n in d["profiles"].items()),
        "lens planes      " + ", ".join(f"z = {pl['z']:g} ({pl['n_potentials']})" for pl in d["planes"]),
        f"cosmology        H0 = {c['H0']:g}, Om = {c['Om0']:g}, OL = {c['Ode0']:g} ({c.get('source', '')})",
    ]
    rec = d["lens_descriptor"]
    if rec:
        lines.insert(1, f"catalogue        {rec['cluster']}, team {rec['team']}, {rec['method']}, version "
                        f"{rec['version']}: {rec['reference']}")
    if d["system_redshifts"]:
        lines.append("system redshifts " + ", ".join(f"{k.rstrip('.')}: {v:.4f}" for k, v in d["system_redshifts"].items()))
    r = d["realisations"]
    lines.append(f"realisations     {r['n']}" + (f" in {r['file']}" if r.get("file") else "")
                 + (f"  ({r['note']})" if r.get("note") else ""))
    if d["realisation"]:
        lines.append(f"this model       realisation {d['realisation']}")
    for w in d["warnings"]:
        lines.append(f"warning          {w}")
    print("\n".join(lines))
    return 0


def _default_image_sets() -> dict:
    from ..images.scoring import DEFAULT_IMAGE_SETS

    return DEFAULT_IMAGE_SETS


def run_check_images(args) -> int:
    """``hilens lens check-images MODEL CATALOGUE`` (Lenstool's chires.dat), or the common-set score
    (:func:`run_score_images`) for @CLUSTER, a non-Lenstool model, --images or no CATALOGUE."""
    from ..lens.lenstool import LenstoolModel
    from ..lens.registry import load_lens

    spec = str(args.model).strip()
    if spec.startswith("@") or args.images is not None or args.catalogue is None:
        return run_score_images(args)
    model = (load_lens_model(spec) if spec.split("#", 1)[0].strip().endswith(".par")
             else load_lens(spec, args.z_lens))
    if not isinstance(model, LenstoolModel):
        return run_score_images(args, [model])
    cat = read_image_catalogue(args.catalogue)
    zs = None
    if args.z_from:
        zs = redshifts_from_chires(read_chires(args.z_from), cat, model)
    sigma, sigma_from = _sigma_pos_source(args, model)
    res = check_images(model, cat, redshifts=zs, barycentre=args.barycentre, sigma_pos=sigma)
    rows = [{"id": s.id, "z": s.z, "n_images": s.n_images, "rms_source_arcsec": s.rms_source_arcsec,
             "rms_image_arcsec": s.rms_image_arcsec, "n_found": s.n_found, "chi2_pos": s.chi2_pos,
             "chi2_pos_not_reached": [i for i, f in zip(s.image_ids, s.found_lenstool) if not f]}
            for s in res.systems]
    if args.json:
        json.dump({"model": res.model, "catalogue": res.catalogue, "barycentre": res.barycentre,
                   "cosmology": res.cosmology, "chi2_pos": res.chi2_pos, "sigma_pos": res.sigma_pos,
                   "sigma_pos_from": sigma_from, "systems": rows,
                   **({"chi2_pos_note": _NO_SIGMA} if res.chi2_pos is None else {}),
                   "skipped": [{"id": i, "reason": why} for i, why in res.skipped]}, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(f"# model {res.model}, catalogue {res.catalogue}, barycentre {res.barycentre}, cosmology {res.cosmology}")
    print(f"{'id':>8} {'z':>8} {'n_images':>8} {'rms_source_arcsec':>18} {'rms_image_arcsec':>17} {'chi2_pos':>9}")
    for r in rows:
        note = "" if r["n_found"] == r["n_images"] else f"  ({r['n_images'] - r['n_found']} image(s) not found)"
        c2 = "n/a" if r["chi2_pos"] is None else f"{r['chi2_pos']:.2f}"
        if r["chi2_pos_not_reached"]:
            note += f"  (chi2_pos: {', '.join(r['chi2_pos_not_reached'])} not reached, counted 0)"
        print(f"{r['id']:>8} {r['z']:8.4f} {r['n_images']:8d} {r['rms_source_arcsec']:18.3f} "
              f"{r['rms_image_arcsec']:17.3f} {c2:>9}{note}")
    if res.chi2_pos is None:
        print(f"# chi2_pos: n/a ({_NO_SIGMA})")
    else:
        print(f"# chi2_pos {res.chi2_pos:.2f} (sigma: {res.sigma_pos}; from {sigma_from})")
    for i, why in res.skipped:
        print(f"# skipped {i}: {why}")
    return 0


def run_score_images(args, models=None) -> int:
    """``hilens lens check-images @CLUSTER [--images CAT]``: every model on one common image set, one table."""
    from ..images.scoring import (DEFAULT_MATCH_RADIUS_ARCSEC, DEFAULT_SIGMA_POS_ARCSEC, common_image_set,
                                  score_models)
    from ..lens.registry import expand_lens_specs, lens_descriptor_record, load_lens

    for flag, val in (("--z-from", args.z_from), ("--setup", args.setup)):
        if val is not None:
            raise InputError(f"{flag} is for one Lenstool model on its own catalogue (chires.dat); scoring on a "
                             f"common image set uses the catalogue's spectroscopic redshifts and --sigma-pos ARCSEC")
    sigma = DEFAULT_SIGMA_POS_ARCSEC
    if args.sigma_pos is not None:
        try:
            sigma = float(args.sigma_pos)
        except ValueError:
            raise InputError(f"--sigma-pos {args.sigma_pos!r}: scoring a common image set takes one positional "
                             f"error in arcsec (per-image 'catalogue' errors belong to one team's catalogue)") from None
    radius = DEFAULT_MATCH_RADIUS_ARCSEC if args.match_radius is None else args.match_radius
    spec = str(args.model).strip()
    cluster = spec[1:].strip() if spec.startswith("@") else None
    if models is None:
        models = [load_lens(s, None if len(expand_lens_specs([spec])) > 1 else args.z_lens)
                  for s in expand_lens_specs([spec])]
    if cluster is None:
        cluster = next((r.get("cluster") for r in (lens_descriptor_record(m) or {} for m in models)
                        if r.get("cluster")), None)
    if args.images is not None and args.catalogue is not None:
        raise InputError(f"give the image set once: CATALOGUE {args.catalogue} or --images {args.images}")
    images = args.images if args.images is not None else args.catalogue
    iset = common_image_set(cluster, images) if images is not None or cluster is not None else None
    if iset is None:
        raise InputError(f"{spec}: the model names no cluster (not a lens-catalogue model): give CATALOGUE or "
                         f"--images CAT")
    tab = score_models(models, iset, cluster=cluster, sigma_pos_arcsec=sigma, match_radius_arcsec=radius,
                       barycentre=args.barycentre, pixel_arcsec=args.pixel, cosmology=args.cosmology)
    if args.json:
        json.dump(tab.to_dict(), sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(tab.table())
    return 0


#: why chi2_pos is null: said in the table and in the JSON
_NO_SIGMA = ("the model's positional errors are unknown: no --sigma-pos, and no 'sigposArcsec' (or 'forme -10') "
             "in the image block of --setup, of the model's .par or of a bestopt.par beside it; give --sigma-pos "
             "ARCSEC|catalogue or --setup PAR")


def _sigma_pos_source(args, model):
    """(positional error for chi2_pos, where it came from): --sigma-pos, else the image block of
    --setup, of the model's own .par, else of ``bestopt.par`` beside it; (None, None) if none has one."""
    from ..lens.lenstool.par import image_position_errors, read_par

    if args.sigma_pos is not None:
        return args.sigma_pos, "--sigma-pos"
    cands = []
    if args.setup:
        if not Path(args.setup).is_file():
            raise InputError(f"--setup {args.setup}: not a file")
        cands.append(Path(args.setup))
    mpath = getattr(model, "path", None)
    if mpath:
        cands.append(Path(mpath))
        cands.append(Path(mpath).with_name("bestopt.par"))
    for c in cands:
        if c.is_file():
            v = image_position_errors(read_par(str(c)))
            if v is not None:
                return v, str(c)
    return None, None


def main(argv=None) -> int:
    """Run ``hilens lens ...`` alone (for tests): ``main(["info", "best.par"])``."""
    parser = argparse.ArgumentParser(prog="hilens")
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["lens"] + list(argv or []))
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
