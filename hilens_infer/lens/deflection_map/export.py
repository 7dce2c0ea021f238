"""Export of any lens model to HFF-convention FITS maps (deflection, kappa, gamma, magnification).

Holds the product names (``DEFLECTION_PRODUCTS``, ``DERIVED_PRODUCTS``, ``zNN-magnif``), the HFF
file names (:func:`hff_filename`), the chunked jitted evaluation of a model's deflection or its
Jacobian, :func:`write_hff_maps`, and :func:`export_lens_maps` (``hilens lens export``: any model, a
multi-plane one through its effective deflection at one source redshift).

Writing (:func:`write_hff_maps`): any :class:`~hilens_infer.lens.base.LensModel` is evaluated at
the pixel centres of a North-up TAN grid (``SkyFrame.grid_wcs``) and written in the HFF convention
(package docstring). ``kappa``/``gamma1``/``gamma2``/``gamma`` come from the Jacobian A_kl = d alpha_k/d theta_l
in the **map's pixel-axis frame** (x West, y North): kappa = (A_xx + A_yy)/2,
gamma1 = (A_xx - A_yy)/2, gamma2 = (A_xy + A_yx)/2; under the x -> -x flip gamma1 is unchanged and
**gamma2 has the opposite sign of the internal (x East) frame**. A is from second-order central
finite differences of the written deflection map (default, one-sided second order at the edges;
works for any model) or from JAX autodiff of the model's deflection (``derivatives="autodiff"``).
Magnification for a source at z: mu = 1 / ((1 - e kappa)^2 - e^2 gamma^2), e = D_LS/D_S
(Bartelmann & Schneider 2001, Phys. Rep. 340, 291, Sect. 3.1), or with
``magnification="determinant"`` mu = 1 / det(I - e A) from the full Jacobian (needed when A is not
symmetric, as for the effective deflection of a multi-plane model). Models with several lens
planes have no D_LS/D_S = 1 map; :class:`EffectiveDeflectionLens` wraps one for a single source
redshift (the effective deflection rescaled to D_LS/D_S = 1 of the main plane), which
:func:`export_lens_maps` (``hilens lens export --z-source``) writes, recording it in the headers (``header_cards``).
"""
from __future__ import annotations

import re
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from astropy.io import fits

from ..._version import __version__
from ...cosmology import Cosmology, default_cosmology
from ...errors import FileFormatError, InputError
from ...sky import SkyFrame
from ...validate import in_range
from ..base import model_cosmology
from .effective import EffectiveDeflectionLens
from .model import DeflectionMapLens

#: deflection products of the HFF release
DEFLECTION_PRODUCTS = ("x-arcsec-deflect", "y-arcsec-deflect", "x-pixels-deflect", "y-pixels-deflect")
#: products derived from the deflection Jacobian (all for D_LS/D_S = 1)
DERIVED_PRODUCTS = ("kappa", "gamma", "gamma1", "gamma2")


def hff_filename(product: str, prefix: str | None = None, cluster: str | None = None, team: str | None = None,
                 version: str | None = None) -> str:
    """``hlsp_frontier_model_<cluster>_<team>_<version>_<product>.fits`` if all three are given, else
    ``<prefix>_<product>.fits``."""
    if cluster and team and version:
        return f"hlsp_frontier_model_{cluster}_{team}_{version}_{product}.fits"
    if any((cluster, team, version)):
        raise InputError("give all of cluster, team and version (HFF file names), or none and a prefix")
    if not prefix:
        raise InputError("prefix must be given when cluster/team/version are not")
    return f"{prefix}_{product}.fits"


def _magnif_product(z: float) -> str:
    z = float(z)
    if z == round(z):
        return f"z{int(round(z)):02d}-magnif"
    return "z" + f"{z:g}".replace(".", "p") + "-magnif"


def _parse_products(products, z_magnif):
    prods = []
    zs = {}
    for p in products:
        m = re.fullmatch(r"z(\d+)-magnif", p)
        if m:
            zs[p] = float(m.group(1))
        elif p in DEFLECTION_PRODUCTS or p in DERIVED_PRODUCTS:
            if p not in prods:
                prods.append(p)
        else:
            raise InputError(f"unknown product {p!r}; expected one of {DEFLECTION_PRODUCTS + DERIVED_PRODUCTS} "
                             "or 'zNN-magnif'")
    for z in (z_magnif or ()):
        zs[_magnif_product(z)] = float(in_range("z_magnif", z, 0.0, None, lo_open=True))
    return prods, zs


def _evaluator(model, fn):
    """Chunk evaluator of fn(model, x, y) -> arrays: jitted (model closed over) with eager fallback."""
    if isinstance(model, DeflectionMapLens):
        return lambda x, y: fn(model, x, y)  # its kernel is jitted with the maps as arguments
    jitted = jax.jit(lambda x, y: fn(model, x, y))
    state = {"jit": True}
    tracer_errors = (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError,
                     jax.errors.TracerBoolConversionError, jax.errors.TracerIntegerConversionError)

    def run(x, y):
        if state["jit"]:
            try:
                return jitted(x, y)
            except tracer_errors:
                state["jit"] = False
        return fn(model, x, y)

    return run


def _defl_fn(model, x, y):
    ax, ay = model.deflection_arcsec(x, y)
    return jnp.stack([jnp.asarray(ax), jnp.asarray(ay)])


def _jac_fn(model, x, y):
    def one(xy):
        ax, ay = model.deflection_arcsec(xy[0], xy[1])
        return jnp.stack([ax, ay])

    return jax.vmap(jax.jacfwd(one))(jnp.stack([x, y], axis=-1))  # [n, k, l] = d alpha_k / d theta_l


def write_hff_maps(model, out_dir, prefix: str | None = None, pixel_arcsec: float | None = None,
                   size_arcsec=None, *, nx: int | None = None, ny: int | None = None, centre=None,
                   products=("x-arcsec-deflect", "y-arcsec-deflect"), z_magnif=None,
                   cosmology: Cosmology | None = None, cluster: str | None = None, team: str | None = None,
                   version: str | None = None, derivatives: str = "finite-difference", dtype="float64",
                   chunk_pixels: int = 262144, overwrite: bool = False, header_cards=None,
                   magnification: str = "kappa-gamma") -> dict:
    """Evaluate a lens model on a North-up TAN grid and write HFF-convention FITS maps.

    Parameters
    ----------
    model:
        Any :class:`~hilens_infer.lens.base.LensModel` (deflection (East, North) arcsec, D_LS/D_S = 1).
    out_dir:
        Output directory (created if needed).
    prefix / cluster, team, version:
        File names ``<prefix>_<product>.fits``, or ``hlsp_frontier_model_<cluster>_<team>_<version>_<product>.fits``.
    pixel_arcsec:
        Pixel size in arcsec.
    size_arcsec or nx, ny:
        Field size (scalar or (x, y), arcsec; nx = round(size_x / pixel)) or pixel counts (>= 3).
    centre:
        (RA, Dec) deg of the grid centre, or a SkyFrame (grid centred on its reference); default:
        the model's frame. The WCS is ``SkyFrame(centre).grid_wcs(...)`` (tangent point at the grid
        centre, CDELT1 < 0).
    products:
        Any of ``x-/y-arcsec-deflect``, ``x-/y-pixels-deflect`` (pixel axes, +x West, +y North),
        ``kappa``, ``gamma1``, ``gamma2`` (pixel-axis frame: gamma2 sign opposite to x East),
        ``gamma`` = sqrt(gamma1^2 + gamma2^2), ``zNN-magnif`` (source at z = NN); all for
        D_LS/D_S = 1 except the magnification.
    z_magnif:
        Extra source redshifts for ``zNN-magnif`` maps: mu = 1/((1 - e kappa)^2 - e^2 gamma^2),
        e = D_LS/D_S from ``cosmology`` (default Planck 2015). Non-integer z are named e.g. ``z1p5-magnif``.
    derivatives:
        ``"finite-difference"`` (default; second-order central differences of the sampled deflection
        map, one-sided second order at the edges, error O(h^2)) or ``"autodiff"`` (JAX forward-mode
        Jacobian of ``model.deflection_arcsec``; needs a differentiable model; for a
        :class:`DeflectionMapLens` it gives the one-sided slope of a bilinear cell, first order
        only, so keep the default there).
    dtype:
        On-disk data type ("float64" default, or "float32" as many HFF maps).
    chunk_pixels:
        Pixels per model evaluation (bounds memory).
    header_cards:
        Extra header cards for every file: a sequence of ``(key, value[, comment])``; keys
        ``COMMENT``/``HISTORY`` add such lines (e.g. the provenance of an effective multi-plane map).
    magnification:
        ``"kappa-gamma"`` (default): mu = 1/((1 - e kappa)^2 - e^2 gamma^2), which assumes a
        symmetric Jacobian (one lens plane); ``"determinant"``: mu = 1/det(I - e d alpha/d theta)
        with the full Jacobian, exact also for the effective deflection of a multi-plane model
        (whose Jacobian has an antisymmetric part; Schneider, Ehlers & Falco 1992, Sect. 9.1).

    Returns
    -------
    dict product -> Path of the written files.
    """
    if pixel_arcsec is None:
        raise InputError("pixel_arcsec must be given")
    pixel = in_range("pixel_arcsec", pixel_arcsec, 0.0, None, lo_open=True, unit="arcsec")
    if derivatives not in ("finite-difference", "autodiff"):
        raise InputError(f"derivatives must be 'finite-difference' or 'autodiff', got {derivatives!r}")
    if magnification not in ("kappa-gamma", "determinant"):
        raise InputError(f"magnification must be 'kappa-gamma' or 'determinant', got {magnification!r}")
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise InputError(f"dtype must be float32 or float64, got {dtype}")
    if nx is None or ny is None:
        if size_arcsec is None:
            raise InputError("give size_arcsec or both nx and ny")
        sx, sy = (size_arcsec, size_arcsec) if np.ndim(size_arcsec) == 0 else tuple(size_arcsec)
        sx = in_range("size_arcsec (x)", sx, 0.0, None, lo_open=True, unit="arcsec")
        sy = in_range("size_arcsec (y)", sy, 0.0, None, lo_open=True, unit="arcsec")
        nx = nx if nx is not None else int(round(sx / pixel))
        ny = ny if ny is not None else int(round(sy / pixel))
    nx, ny = int(nx), int(ny)
    if nx < 3 or ny < 3:
        raise InputError(f"the grid must have at least 3 x 3 pixels, got nx = {nx}, ny = {ny}")
    prods, magnif = _parse_products(products, z_magnif)
    if not prods and not magnif:
        raise InputError("no products requested")
    names = {p: hff_filename(p, prefix, cluster, team, version) for p in list(prods) + list(magnif)}
    out_dir = Path(out_dir)
    if not overwrite:
        for p, nm in names.items():
            if (out_dir / nm).exists():
                raise FileFormatError(out_dir / nm, "exists; pass overwrite=True to replace it")

    if centre is None:
        out_frame = model.frame
    elif isinstance(centre, SkyFrame):
        out_frame = centre
    else:
        ra_c, dec_c = centre
        out_frame = SkyFrame(float(ra_c), float(dec_c))
    wcs = out_frame.grid_wcs(nx, ny, pixel)
    same = (out_frame.ra0_deg == model.frame.ra0_deg) and (out_frame.dec0_deg == model.frame.dec0_deg)
    # vector conversion model frame -> output-grid frame (constant Jacobian at the grid centre)
    if same:
        jv = np.eye(2)
    else:
        xc, yc = model.frame.to_offsets(out_frame.ra0_deg, out_frame.dec0_deg)
        st = 1.0

        def m2o(a, b):
            return np.array(out_frame.to_offsets(*model.frame.to_radec(a, b)))

        jv = np.column_stack([(m2o(xc + st, yc) - m2o(xc - st, yc)) / (2 * st),
                              (m2o(xc, yc + st) - m2o(xc, yc - st)) / (2 * st)])
    flip = np.diag([-1.0, 1.0])  # (East, North) -> pixel axes (West, North)
    to_pix = flip @ jv

    need_jac = any(p in DERIVED_PRODUCTS for p in prods) or bool(magnif)
    need_defl = any(p in DEFLECTION_PRODUCTS for p in prods) or (need_jac and derivatives == "finite-difference")
    a_pix = np.empty((2, ny, nx), dtype=np.float64) if need_defl else None
    jac_pix = np.empty((2, 2, ny, nx), dtype=np.float64) if (need_jac and derivatives == "autodiff") else None

    i_idx = np.arange(nx, dtype=np.float64)
    rows = max(1, int(chunk_pixels) // nx)
    ev_defl = _evaluator(model, _defl_fn) if need_defl else None
    ev_jac = _evaluator(model, _jac_fn) if jac_pix is not None else None
    full = rows * nx
    for r0 in range(0, ny, rows):
        r1 = min(ny, r0 + rows)
        jj, ii = np.meshgrid(np.arange(r0, r1, dtype=np.float64), i_idx, indexing="ij")
        xo = -(ii - (nx - 1) / 2.0) * pixel  # grid_wcs: exact TAN offsets of the pixel centres
        yo = (jj - (ny - 1) / 2.0) * pixel
        if same:
            xm, ym = xo.ravel(), yo.ravel()
        else:
            xm, ym = model.frame.to_offsets(*out_frame.to_radec(xo.ravel(), yo.ravel()))
        n = xm.size
        if n < full:  # pad to a fixed chunk shape (one compilation)
            xm = np.concatenate([xm, np.full(full - n, xm[-1])])
            ym = np.concatenate([ym, np.full(full - n, ym[-1])])
        xj, yj = jnp.asarray(xm), jnp.asarray(ym)
        if ev_defl is not None:
            a = np.asarray(ev_defl(xj, yj))[:, :n]
            a_pix[:, r0:r1, :] = (to_pix @ a).reshape(2, r1 - r0, nx)
        if ev_jac is not None:
            jm = np.asarray(ev_jac(xj, yj))[:n]  # (n, 2, 2) in the model frame
            # d alpha_pix / d theta_pix = T A T^-1 with T = to_pix (vectors and positions alike)
            jp = np.einsum("ak,nkl,lb->abn", to_pix, jm, np.linalg.inv(to_pix))
            jac_pix[:, :, r0:r1, :] = jp.reshape(2, 2, r1 - r0, nx)
    if a_pix is not None and not np.all(np.isfinite(a_pix)):
        nbad = int(a_pix.size - np.count_nonzero(np.isfinite(a_pix)))
        raise InputError(f"model '{model.name}' returned {nbad} non-finite deflection value(s) on the grid")

    if need_jac and derivatives == "finite-difference":
        jac_pix = np.empty((2, 2, ny, nx), dtype=np.float64)
        for k in range(2):
            # theta_x (West) increases with i, theta_y (North) with j; spacing = pixel
            jac_pix[k, 0] = np.gradient(a_pix[k], pixel, axis=1, edge_order=2)
            jac_pix[k, 1] = np.gradient(a_pix[k], pixel, axis=0, edge_order=2)

    out = {}
    if need_jac:
        kappa = 0.5 * (jac_pix[0, 0] + jac_pix[1, 1])
        g1 = 0.5 * (jac_pix[0, 0] - jac_pix[1, 1])
        g2 = 0.5 * (jac_pix[0, 1] + jac_pix[1, 0])
        gam = np.hypot(g1, g2)
        out.update({"kappa": kappa, "gamma1": g1, "gamma2": g2, "gamma": gam})
    if a_pix is not None:
        out.update({"x-arcsec-deflect": a_pix[0], "y-arcsec-deflect": a_pix[1],
                    "x-pixels-deflect": a_pix[0] / pixel, "y-pixels-deflect": a_pix[1] / pixel})
    cosmo = cosmology or default_cosmology()
    zinfo = {}
    for p, z in magnif.items():
        e = float(cosmo.lens_efficiency(model.z_lens, z))
        with np.errstate(divide="ignore"):
            if magnification == "determinant":
                out[p] = 1.0 / ((1.0 - e * jac_pix[0, 0]) * (1.0 - e * jac_pix[1, 1])
                                - e * e * jac_pix[0, 1] * jac_pix[1, 0])
            else:
                out[p] = 1.0 / ((1.0 - e * out["kappa"]) ** 2 - e**2 * out["gamma"] ** 2)
        zinfo[p] = (z, e)

    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    for p in list(prods) + list(magnif):
        hdr = wcs.to_header()
        hdr["HLPROD"] = (p, "product")
        mname = str(model.name)
        hdr["HLMODEL"] = (mname, "lens model name") if len(mname) <= 47 else mname[:68]   # card <= 80 chars
        hdr["ZLENS"] = (float(model.z_lens), "lens redshift")
        hdr["PIXSCALE"] = (pixel, "[arcsec/pixel] pixel scale")
        if p.endswith("magnif"):
            z, e = zinfo[p]
            hdr["ZSOURCE"] = (z, "source redshift of the magnification")
            hdr["LENSEFF"] = (e, "D_LS/D_S used")
            hdr["COSMO"] = (cosmo.name[:68], "cosmology of D_LS/D_S")
            hdr["BUNIT"] = ("", "magnification (signed)")
        else:
            hdr["DLSDS"] = (1.0, "values scaled to D_LS/D_S = 1")
            if p.endswith("arcsec-deflect"):
                hdr["BUNIT"] = ("arcsec", "deflection along the pixel axis")
            elif p.endswith("pixels-deflect"):
                hdr["BUNIT"] = ("pixel", "deflection along the pixel axis")
            else:
                hdr["BUNIT"] = ("", "dimensionless")
        if p in DERIVED_PRODUCTS or p.endswith("magnif"):
            hdr["DERIVS"] = (derivatives, "how the deflection Jacobian was computed")
        hdr["COMMENT"] = "Values scaled to D_LS/D_S = 1 (deflection, kappa, gamma)."
        hdr["COMMENT"] = "Deflection along the map pixel axes: +x = FITS axis 1 = West (decreasing RA),"
        hdr["COMMENT"] = "+y = axis 2 = North; source position = image position - deflection."
        hdr["COMMENT"] = "gamma1/gamma2 in the pixel-axis frame (x West, y North)."
        if cluster:
            hdr["CLUSTER"] = cluster
            hdr["TEAM"] = team
            hdr["MVERSION"] = (version, "model version")
        if p.endswith("magnif"):
            hdr["MAGNIF"] = (magnification, "mu formula (kappa-gamma or determinant)")
        for card in (header_cards or ()):
            if card[0] in ("COMMENT", "HISTORY"):
                hdr[card[0]] = str(card[1])
            else:
                hdr[card[0]] = tuple(card[1:]) if len(card) > 2 else card[1]
        hdr["ORIGIN"] = f"hilens_infer {__version__}"
        path = out_dir / names[p]
        if path.exists() and not overwrite:
            raise FileFormatError(path, "exists; pass overwrite=True to replace it")
        fits.PrimaryHDU(data=np.ascontiguousarray(out[p], dtype=dtype), header=hdr).writeto(path, overwrite=overwrite)
        written[p] = path
    return written


# =============================================================================================
# any lens model as HFF maps (``hilens lens export``)
# =============================================================================================
def n_planes(model) -> int:
    """Number of lens planes of ``model`` (``len(model.planes)``; 1 for a model without ``planes``)."""
    return len(getattr(model, "planes", ()) or ()) or 1


def multiplane_error(model) -> InputError:
    """The error for a multi-plane model exported without a source redshift (it has no D_LS/D_S = 1 map)."""
    zs = ", ".join(f"{z:g}" for z in getattr(model, "z_planes", []))
    return InputError(
        f"{model.name} has {n_planes(model)} lens planes (z = {zs}): a multi-plane model has no single "
        f"D_LS/D_S = 1 deflection map; give --z-source Z to export the effective deflection for sources at "
        f"Z, (theta - beta(Z)) / (D_LS/D_S)(z_main, Z), rescaled to D_LS/D_S = 1 of the main plane "
        f"(z = {model.z_lens:g}); it is exact for sources at Z only")


def _safe_prefix(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip("_") or "model"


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
    ``ZPLANES``, ``COSMO`` and COMMENT lines). ``cosmology`` defaults to the model's own, else Planck 2015
    (:func:`~hilens_infer.lens.base.model_cosmology`). ``z_source`` given for a single-plane model is not used
    (a UserWarning says so).

    Returns a dict: ``files`` {product: Path}, ``nx``, ``ny``, ``pixel_arcsec``, ``multiplane``,
    ``z_source``, ``cosmology``.
    """

    cosmo = cosmology or model_cosmology(model, fallback=Cosmology.planck15())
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
    multi = n_planes(model) > 1
    files = {}
    if not multi:
        if z_source is not None:
            warnings.warn(f"{model.name} is a single-plane model: its D_LS/D_S = 1 map does not depend on the source "
                          f"redshift; --z-source {z_source:g} is not used", UserWarning, stacklevel=2)
        files.update(write_hff_maps(model, out_dir, products=products, z_magnif=zm, header_cards=base_cards,
                                    **common))
        zs_used = None
    else:
        if z_source is None:
            raise multiplane_error(model)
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
    with fits.open(any_file) as h:
        ny, nx = h[0].data.shape
    return {"files": files, "nx": int(nx), "ny": int(ny), "pixel_arcsec": float(pixel_arcsec), "multiplane": multi,
            "z_source": zs_used, "cosmology": cosmo.name, "version": __version__}
