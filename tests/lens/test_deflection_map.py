"""HFF deflection maps: read/write round trip, sign and cos(Dec) conventions, formats, footprint, errors.

The reference lens is a cored isothermal sphere defined here (potential psi = b sqrt(r^2 + s^2)):
alpha = b (dx, dy) / sqrt(r^2 + s^2), kappa = b (r^2 + 2 s^2) / (2 D^3), gamma1 = b (dy^2 - dx^2) / (2 D^3),
gamma2 = -b dx dy / D^3 (internal frame, x East), D = sqrt(r^2 + s^2).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from astropy.io import fits
from astropy.wcs import WCS

from hilens_infer import random as hrandom
import hilens_infer  # noqa: F401
from hilens_infer.cosmology import default_cosmology
from hilens_infer.errors import FileFormatError, FootprintError, InputError
from hilens_infer.lens.base import LensModel, ray_shoot_single_plane
from hilens_infer.lens.deflection_map import (
    DeflectionMapLens,
    find_hff_pair,
    open_hff_lens,
    read_hff_maps,
    write_hff_maps,
)
from hilens_infer.sky import SkyFrame

RA0, DEC0 = 150.0, -30.0
ZL, ZS = 0.3, 2.0


@dataclass(frozen=True)
class CoredSIS:
    """Cored isothermal sphere in its frame (arcsec, x East, y North), D_LS/D_S = 1."""

    frame: SkyFrame = SkyFrame(RA0, DEC0)
    b: float = 10.0
    s: float = 2.0
    x0: float = 7.3
    y0: float = -4.1
    z_lens: float = ZL
    name: str = "cored-sis"

    def deflection_arcsec(self, x, y):
        dx = jnp.asarray(x, dtype=jnp.float64) - self.x0
        dy = jnp.asarray(y, dtype=jnp.float64) - self.y0
        d = jnp.sqrt(dx * dx + dy * dy + self.s**2)
        return self.b * dx / d, self.b * dy / d

    def source_positions(self, x, y, z_source, cosmology=None):
        return ray_shoot_single_plane(self, x, y, z_source, cosmology)

    def footprint(self):
        return None

    def kappa_gamma(self, x, y):
        dx, dy = np.asarray(x) - self.x0, np.asarray(y) - self.y0
        d = np.sqrt(dx * dx + dy * dy + self.s**2)
        k = self.b * (dx * dx + dy * dy + 2 * self.s**2) / (2 * d**3)
        g1 = self.b * (dy * dy - dx * dx) / (2 * d**3)
        g2 = -self.b * dx * dy / d**3
        return k, g1, g2


# --- independent sky geometry (vector form of the gnomonic projection) ---------------------
ARCSEC = 180.0 / np.pi * 3600.0


def _basis(ra, dec):
    a, d = np.deg2rad(ra), np.deg2rad(dec)
    r = np.array([np.cos(d) * np.cos(a), np.cos(d) * np.sin(a), np.sin(d)])
    e = np.array([-np.sin(a), np.cos(a), 0.0])
    n = np.cross(r, e)
    return r, e, n


def tan_fwd(ra, dec, ra0=RA0, dec0=DEC0):
    a, d = np.deg2rad(np.asarray(ra)), np.deg2rad(np.asarray(dec))
    v = np.stack([np.cos(d) * np.cos(a), np.cos(d) * np.sin(a), np.sin(d)], -1)
    r, e, n = _basis(ra0, dec0)
    w = v @ r
    return (v @ e) / w * ARCSEC, (v @ n) / w * ARCSEC


def tan_inv(xi, eta, ra0=RA0, dec0=DEC0):
    r, e, n = _basis(ra0, dec0)
    v = r + np.asarray(xi)[..., None] / ARCSEC * e + np.asarray(eta)[..., None] / ARCSEC * n
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return np.mod(np.rad2deg(np.arctan2(v[..., 1], v[..., 0])), 360.0), np.rad2deg(np.arcsin(v[..., 2]))


def sep_arcsec(ra1, dec1, ra2, dec2):
    v1 = np.stack(_vec(ra1, dec1), -1)
    v2 = np.stack(_vec(ra2, dec2), -1)
    return np.arctan2(np.linalg.norm(np.cross(v1, v2), axis=-1), np.sum(v1 * v2, -1)) * ARCSEC


def _vec(ra, dec):
    a, d = np.deg2rad(np.asarray(ra)), np.deg2rad(np.asarray(dec))
    return np.cos(d) * np.cos(a), np.cos(d) * np.sin(a), np.sin(d)


def make_wcs(n, pixel, rot_deg=0.0, crval=(RA0, DEC0)):
    """TAN WCS, CRPIX at the centre, pixel axes rotated by rot_deg (counter-clockwise, East of North)."""
    c, s = np.cos(np.deg2rad(rot_deg)), np.sin(np.deg2rad(rot_deg))
    rot = np.array([[c, -s], [s, c]])
    u = rot @ np.array([[-1.0, 0.0], [0.0, 1.0]])  # columns: on-sky (E, N) direction of pixel axes 1, 2
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crval = list(crval)
    w.wcs.crpix = [(n - 1) / 2 + 1, (n - 1) / 2 + 1]
    w.wcs.cd = u * pixel / 3600.0
    w.wcs.radesys = "ICRS"
    return w, u


def manual_maps(lens, n, pixel, rot_deg=0.0):
    """HFF pixel-axis maps of ``lens`` built independently of the module (astropy + vector TAN)."""
    w, u = make_wcs(n, pixel, rot_deg)
    jj, ii = np.mgrid[0:n, 0:n].astype(float)
    ra, dec = w.all_pix2world(ii, jj, 0)
    xi, eta = tan_fwd(ra, dec, lens.frame.ra0_deg, lens.frame.dec0_deg)
    ae, an = (np.asarray(a) for a in lens.deflection_arcsec(xi, eta))
    # components along the pixel axes (orthonormal): a_k = u_k . alpha
    return u[0, 0] * ae + u[1, 0] * an, u[0, 1] * ae + u[1, 1] * an, w


def write_pair(tmp_path, ax, ay, w, stem="m", unit="arcsec", dtype=None, header_extra=None, ext=False):
    paths = []
    for comp, a in (("x", ax), ("y", ay)):
        h = w.to_header()
        for k, v in (header_extra or {}).items():
            h[k] = v
        data = a if dtype is None else a.astype(dtype)
        p = tmp_path / f"{stem}_{comp}-{unit}-deflect.fits"
        if ext:
            fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(data=data, header=h)]).writeto(p)
        else:
            fits.PrimaryHDU(data=data, header=h).writeto(p)
        paths.append(p)
    return paths


def bilinear_bound(lens, x, y, h, rotated=False, halfwidth=1.5, k=7):
    """Per-point bound on the bilinear error of each deflection component (arcsec).

    |f - I f| <= h^2/8 (max|f_uu| + max|f_vv|) over the cell, u, v the grid axes. The maxima are
    taken over a k x k sample of a square of half-width ``halfwidth * h`` around the point (which
    contains its cell for any grid orientation). For a rotated grid |f_uu| <= ||Hess f||_2.
    """
    def comp(c):
        return lambda p: lens.deflection_arcsec(p[0], p[1])[c]

    t = np.linspace(-halfwidth * h, halfwidth * h, k)
    ox, oy = np.meshgrid(t, t)
    px = (np.asarray(x)[:, None] + ox.ravel()[None]).ravel()
    py = (np.asarray(y)[:, None] + oy.ravel()[None]).ravel()
    pts = jnp.stack([px, py], -1)
    out = []
    for c in range(2):
        hess = np.asarray(jax.vmap(jax.hessian(comp(c)))(pts))  # (m, 2, 2)
        if rotated:
            per = 2 * np.linalg.norm(hess, ord=2, axis=(1, 2))
            b = per.reshape(len(x), -1).max(1)
        else:
            fxx = np.abs(hess[:, 0, 0]).reshape(len(x), -1).max(1)
            fyy = np.abs(hess[:, 1, 1]).reshape(len(x), -1).max(1)
            b = fxx + fyy
        out.append(h * h / 8.0 * b)
    return out


@pytest.fixture(scope="module")
def sis():
    return CoredSIS()


@pytest.fixture(scope="module")
def written(tmp_path_factory, sis):
    d = tmp_path_factory.mktemp("hff")
    files = write_hff_maps(sis, d, "sis", 0.5, 80.0,
                           products=("x-arcsec-deflect", "y-arcsec-deflect", "x-pixels-deflect", "y-pixels-deflect",
                                     "kappa", "gamma1", "gamma2", "gamma"), z_magnif=[1, 2])
    return d, files


@pytest.fixture(scope="module")
def maplens(written):
    _, f = written
    return read_hff_maps(f["x-arcsec-deflect"], f["y-arcsec-deflect"], ZL)


# ------------------------------------------------------------------------------------------
# (a) round trip and interpolation error
# ------------------------------------------------------------------------------------------
def test_protocol_and_geometry(maplens):
    assert isinstance(maplens, LensModel)
    assert maplens.shape == (160, 160)
    assert maplens.frame == SkyFrame(RA0, DEC0)
    np.testing.assert_allclose(maplens.pixel_scale_arcsec, (0.5, 0.5), rtol=1e-12)
    np.testing.assert_allclose(maplens.meta.vector_matrix, np.diag([-1.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(maplens.footprint(), (-39.75, 39.75, -39.75, 39.75), atol=1e-9)
    assert maplens.meta.wcs_fit_error_pix < 1e-8


def test_exact_at_pixel_centres(maplens, sis):
    n, p = 160, 0.5
    rng = hrandom.rng(0)
    i, j = rng.integers(0, n, 500), rng.integers(0, n, 500)
    i[:4], j[:4] = [0, n - 1, 0, n - 1], [0, 0, n - 1, n - 1]  # corners too
    x, y = -(i - (n - 1) / 2) * p, (j - (n - 1) / 2) * p
    te, tn = sis.deflection_arcsec(x, y)
    for lens in (maplens, maplens.with_options(interpolation="bicubic")):
        ae, an = lens.deflection_arcsec(x, y)
        assert float(jnp.max(jnp.abs(ae - te))) < 1e-10
        assert float(jnp.max(jnp.abs(an - tn))) < 1e-10


def test_bilinear_error_within_h2_over_8_bound(maplens, sis):
    rng = hrandom.rng(1)
    x, y = rng.uniform(-39, 39, 1500), rng.uniform(-39, 39, 1500)
    x[:200], y[:200] = rng.uniform(1, 14, 200), rng.uniform(-11, 3, 200)  # oversample the core
    ae, an = maplens.deflection_arcsec(x, y)
    te, tn = sis.deflection_arcsec(x, y)
    ee, en = np.abs(np.asarray(ae - te)), np.abs(np.asarray(an - tn))
    be, bn = bilinear_bound(sis, x, y, 0.5)
    assert np.all(ee <= 1.02 * be + 1e-12)
    assert np.all(en <= 1.02 * bn + 1e-12)
    # the bound is tight enough to mean something (errors reach a good fraction of it)
    assert max(np.max(ee / be), np.max(en / bn)) > 0.3
    # measured: max |error| = 0.088 arcsec near the 2" core for h = 0.5" (b = 10"), bound 0.156"
    emax = float(np.max(np.hypot(ee, en)))
    assert 0.05 < emax < 0.12


def test_bicubic_third_order_better(maplens, sis):
    rng = hrandom.rng(2)
    x, y = rng.uniform(-39, 39, 3000), rng.uniform(-39, 39, 3000)
    te, tn = sis.deflection_arcsec(x, y)
    e_lin = np.hypot(*(np.asarray(a - t) for a, t in zip(maplens.deflection_arcsec(x, y), (te, tn))))
    cub = maplens.with_options(interpolation="bicubic")
    e_cub = np.hypot(*(np.asarray(a - t) for a, t in zip(cub.deflection_arcsec(x, y), (te, tn))))
    assert e_cub.max() < e_lin.max() / 5  # measured 0.0102" vs 0.088"
    far = np.hypot(x - sis.x0, y - sis.y0) > 15  # smooth region: ~h^3 vs ~h^2
    assert e_cub[far].max() < e_lin[far].max() / 10


def test_jit_with_lens_as_argument(maplens, sis):
    f = jax.jit(lambda lens, x, y: lens.deflection_arcsec(x, y))
    x, y = jnp.array([0.3, -12.1]), jnp.array([5.5, 20.2])
    a = f(maplens, x, y)
    b = maplens.deflection_arcsec(x, y)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-14)
    g = jax.grad(lambda x: maplens.deflection_arcsec(x, 1.0)[0])(20.1)
    assert np.isfinite(float(g))


# ------------------------------------------------------------------------------------------
# (b) sign and cos(Dec) conventions at Dec = -30
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def manual(tmp_path_factory):
    """A North-up map at Dec = -30 built with astropy and an independent TAN, lens off CRVAL."""
    ra_l, dec_l = tan_inv(5.2, -3.1)
    # the truth is defined in the map's own tangent plane (CRVAL), where HFF deflections live
    lens = CoredSIS(frame=SkyFrame(RA0, DEC0), b=8.0, s=1.5, x0=5.2, y0=-3.1)
    n, p = 121, 0.5
    ax, ay, w = manual_maps(lens, n, p)
    d = tmp_path_factory.mktemp("manual")
    xp, yp = write_pair(d, ax, ay, w)
    return dict(lens=lens, n=n, p=p, ax=ax, ay=ay, w=w, dir=d, x=xp, y=yp, ra_l=float(ra_l), dec_l=float(dec_l))


def test_sign_convention_east_point(manual):
    m = manual
    L = read_hff_maps(m["x"], m["y"], ZL)
    # pixel ~10" East of the lens centre, same row: East = decreasing pixel index on a North-up map
    xl, yl = 5.2, -3.1
    c = (m["n"] - 1) / 2
    i = int(round(c - (xl + 10.0) / m["p"]))
    j = int(round(c + yl / m["p"]))
    ra, dec = m["w"].all_pix2world(i, j, 0)
    assert ra > m["ra_l"]  # East of the lens centre
    assert m["ax"][j, i] < 0  # file: deflection along +x (West) is negative, i.e. it points East
    x, y = L.frame.to_offsets(ra, dec)
    ae, an = L.deflection_arcsec(x, y)
    assert float(ae) > 0  # internal: alpha_east > 0 for a point East of an SIS (alpha points away)
    bx, by = L.source_positions(x, y, ZS)
    assert np.hypot(float(bx) - xl, float(by) - yl) < np.hypot(float(x) - xl, float(y) - yl)
    # first-order check of the cos(Dec) factor: Delta RA cos(Dec) = -(D_LS/D_S) alpha_east
    eff = float(default_cosmology().lens_efficiency(ZL, ZS))
    rs, ds = L.frame.to_radec(bx, by)
    d_ra = (float(rs) - float(ra)) * np.cos(np.deg2rad(float(dec))) * 3600
    assert abs(d_ra + eff * float(ae)) < 1e-3  # without cos(Dec) it would be off by 15 %


@pytest.mark.parametrize("frame_kind", ["reference", "lens"])
def test_source_radec_matches_independent(manual, frame_kind):
    m = manual
    frame = None if frame_kind == "reference" else SkyFrame(m["ra_l"], m["dec_l"])
    L = read_hff_maps(m["x"], m["y"], ZL, frame=frame)
    rng = hrandom.rng(3)
    i, j = rng.integers(0, m["n"], 40), rng.integers(0, m["n"], 40)
    ra, dec = m["w"].all_pix2world(i.astype(float), j.astype(float), 0)
    # independent: gnomonic plane of CRVAL (vector formulas), analytic deflection, back to RA/Dec
    eff = float(default_cosmology().lens_efficiency(ZL, ZS))
    lens = m["lens"]
    xi, eta = tan_fwd(ra, dec)
    ax, ay = (np.asarray(a) for a in lens.deflection_arcsec(xi, eta))
    ra_ind, dec_ind = tan_inv(xi - eff * ax, eta - eff * ay)
    # the module: RA/Dec -> frame offsets -> lens equation -> RA/Dec
    x, y = L.frame.to_offsets(ra, dec)
    bx, by = L.source_positions(x, y, ZS)
    ra_m, dec_m = L.frame.to_radec(np.asarray(bx), np.asarray(by))
    assert np.max(sep_arcsec(ra_m, dec_m, ra_ind, dec_ind)) < 1e-6


# ------------------------------------------------------------------------------------------
# (c) pixels variant; (d) float32, big-endian, image extension
# ------------------------------------------------------------------------------------------
def test_pixels_variant_equals_arcsec(manual, tmp_path):
    m = manual
    xp, yp = write_pair(tmp_path, m["ax"] / m["p"], m["ay"] / m["p"], m["w"], unit="pixels")
    La = read_hff_maps(m["x"], m["y"], ZL)
    Lp = read_hff_maps(xp, yp, ZL)
    assert Lp.meta.unit == "pixels"
    rng = hrandom.rng(4)
    x, y = rng.uniform(-25, 25, 500), rng.uniform(-25, 25, 500)
    np.testing.assert_allclose(np.asarray(Lp.deflection_arcsec(x, y)), np.asarray(La.deflection_arcsec(x, y)),
                               rtol=0, atol=1e-12)
    # neutral names: unit from BUNIT or explicit; missing both is an error
    for comp, a in (("x", m["ax"] / m["p"]), ("y", m["ay"] / m["p"])):
        h = m["w"].to_header()
        h["BUNIT"] = "pixel"
        fits.PrimaryHDU(a, h).writeto(tmp_path / f"def{comp}.fits")
        fits.PrimaryHDU(a, m["w"].to_header()).writeto(tmp_path / f"raw{comp}.fits")
    Lb = read_hff_maps(tmp_path / "defx.fits", tmp_path / "defy.fits", ZL)
    np.testing.assert_allclose(np.asarray(Lb.deflection_arcsec(x, y)), np.asarray(La.deflection_arcsec(x, y)),
                               atol=1e-12)
    with pytest.raises(FileFormatError, match="rawx.fits.*arcsec or pixels"):
        read_hff_maps(tmp_path / "rawx.fits", tmp_path / "rawy.fits", ZL)
    Lr = read_hff_maps(tmp_path / "rawx.fits", tmp_path / "rawy.fits", ZL, unit="pixels")
    np.testing.assert_allclose(np.asarray(Lr.deflection_arcsec(x, y)), np.asarray(La.deflection_arcsec(x, y)),
                               atol=1e-12)


@pytest.mark.parametrize("dtype,ext", [(">f4", False), ("<f4", True), (">f8", True), ("<f8", False)])
def test_float32_bigendian_and_extension(manual, tmp_path, dtype, ext):
    m = manual
    xp, yp = write_pair(tmp_path, m["ax"], m["ay"], m["w"], dtype=dtype, ext=ext)
    with fits.open(xp) as h:
        assert h[1 if ext else 0].data.dtype.byteorder in (">", "|")  # FITS is big-endian on disk
    L = read_hff_maps(xp, yp, ZL)
    assert L.meta.dtype.endswith(dtype[1:])
    n, p = m["n"], m["p"]
    i, j = np.arange(0, n, 7), np.arange(0, n, 7)[::-1]
    x, y = L.frame.to_offsets(*m["w"].all_pix2world(i.astype(float), j.astype(float), 0))
    ae, an = L.deflection_arcsec(x, y)
    ref_x = m["ax"][j, i].astype(dtype).astype(np.float64)
    ref_y = m["ay"][j, i].astype(dtype).astype(np.float64)
    np.testing.assert_allclose(np.asarray(ae), -ref_x, atol=1e-9)
    np.testing.assert_allclose(np.asarray(an), ref_y, atol=1e-9)
    # the same from in-memory arrays in either byte order
    La = DeflectionMapLens.from_arrays(m["ax"].astype(dtype), m["ay"].astype(dtype), m["w"], ZL)
    np.testing.assert_allclose(np.asarray(La.deflection_arcsec(x, y)), np.asarray((ae, an)), atol=1e-12)


def test_degenerate_third_axis_accepted(manual, tmp_path):
    m = manual
    paths = []
    for comp, a in (("x", m["ax"]), ("y", m["ay"])):
        h = m["w"].to_header()
        p = tmp_path / f"c_{comp}-arcsec-deflect.fits"
        fits.PrimaryHDU(a[None], h).writeto(p)
        paths.append(p)
    L = read_hff_maps(*paths, ZL)
    assert L.shape == (m["n"], m["n"])


# ------------------------------------------------------------------------------------------
# (e) footprint
# ------------------------------------------------------------------------------------------
def test_footprint_raise_and_mask(maplens):
    x = np.array([0.0, 39.7, 39.8, -50.0, 10.0])
    y = np.array([0.0, 0.0, 0.0, 3.0, -39.76])
    with pytest.raises(FootprintError) as ei:
        maplens.deflection_arcsec(x, y)
    msg = str(ei.value)
    assert "3 of 5 point(s)" in msg and "[0, 159]" in msg and "-39.75" in msg and "sis_x-arcsec-deflect" in msg
    with pytest.raises(FootprintError):
        maplens.source_positions(x, y, ZS)
    mk = maplens.with_options(outside="mask")
    ae, an, inside = mk.deflection_and_mask(x, y)
    np.testing.assert_array_equal(np.asarray(inside), [True, True, False, False, False])
    assert np.all(np.asarray(ae)[2:] == 0) and np.all(np.asarray(an)[2:] == 0)
    assert np.all(np.isfinite(np.asarray(ae)))
    bx, by = mk.source_positions(x, y, ZS)
    np.testing.assert_allclose(np.asarray(bx)[2:], x[2:])
    # pixel-centre edges are inside (tolerance 1e-6 pixel)
    maplens.deflection_arcsec(np.array([-39.75, 39.75]), np.array([39.75, -39.75]))
    # traced calls cannot raise: they behave as mask
    out = jax.jit(lambda a, b: maplens.deflection_arcsec(a, b))(jnp.asarray(x), jnp.asarray(y))
    assert np.all(np.asarray(out[0])[2:] == 0)


# ------------------------------------------------------------------------------------------
# (f) bad input
# ------------------------------------------------------------------------------------------
def test_bad_inputs_name_the_file(manual, tmp_path):
    m = manual
    good_x, good_y = m["x"], m["y"]
    # no celestial WCS
    nowcs = tmp_path / "nowcs_x-arcsec-deflect.fits"
    fits.PrimaryHDU(m["ax"]).writeto(nowcs)
    with pytest.raises(FileFormatError, match="nowcs_x-arcsec-deflect.fits.*no celestial WCS"):
        read_hff_maps(nowcs, good_y, ZL)
    # mismatched shapes
    small_y = tmp_path / "small_y-arcsec-deflect.fits"
    w2, _ = make_wcs(m["n"] - 1, m["p"])
    fits.PrimaryHDU(m["ay"][:-1, :-1], w2.to_header()).writeto(small_y)
    with pytest.raises(FileFormatError, match="small_y-arcsec-deflect.fits.*shape"):
        read_hff_maps(good_x, small_y, ZL)
    # mismatched WCS (reference shifted by 1")
    w3, _ = make_wcs(m["n"], m["p"], crval=(RA0, DEC0 + 1 / 3600))
    shifted = tmp_path / "shift_y-arcsec-deflect.fits"
    fits.PrimaryHDU(m["ay"], w3.to_header()).writeto(shifted)
    with pytest.raises(FileFormatError, match="shift_y-arcsec-deflect.fits.*WCS differs"):
        read_hff_maps(good_x, shifted, ZL)
    # NaN / inf: count and location
    bad = m["ax"].copy()
    bad[3, 5] = np.nan
    bad[3, 9] = np.nan
    bad[40, 7] = np.inf
    nanp = tmp_path / "nan_x-arcsec-deflect.fits"
    fits.PrimaryHDU(bad, m["w"].to_header()).writeto(nanp)
    with pytest.raises(FileFormatError) as ei:
        read_hff_maps(nanp, good_y, ZL)
    msg = str(ei.value)
    assert "nan_x-arcsec-deflect.fits" in msg and "3 of 14641 pixel(s)" in msg
    assert "5..9" in msg and "3..40" in msg and "(5, 3)" in msg
    # missing file
    with pytest.raises(FileFormatError, match="nope_x-arcsec-deflect.fits: file not found"):
        read_hff_maps(tmp_path / "nope_x-arcsec-deflect.fits", good_y, ZL)
    # non-2-D data
    cube = tmp_path / "cube_x-arcsec-deflect.fits"
    h = m["w"].to_header()
    fits.PrimaryHDU(np.stack([m["ax"], m["ax"]]), h).writeto(cube)
    with pytest.raises(FileFormatError, match="cube_x-arcsec-deflect.fits.*2-D"):
        read_hff_maps(cube, good_y, ZL)
    # not FITS at all
    junk = tmp_path / "junk_x-arcsec-deflect.fits"
    junk.write_text("hello")
    with pytest.raises(FileFormatError, match="junk_x-arcsec-deflect.fits"):
        read_hff_maps(junk, good_y, ZL)
    # z_lens is required and checked
    with pytest.raises(InputError, match="z_lens"):
        read_hff_maps(good_x, good_y, None)
    with pytest.raises(InputError, match="z_lens"):
        read_hff_maps(good_x, good_y, -0.1)


# ------------------------------------------------------------------------------------------
# (g) rotated WCS
# ------------------------------------------------------------------------------------------
def test_rotated_wcs_matches_unrotated(tmp_path, sis):
    n, p = 141, 0.5
    ax0, ay0, w0 = manual_maps(sis, n, p, 0.0)
    axr, ayr, wr = manual_maps(sis, n, p, 30.0)
    L0 = read_hff_maps(*write_pair(tmp_path, ax0, ay0, w0, stem="r0"), ZL)
    Lr = read_hff_maps(*write_pair(tmp_path, axr, ayr, wr, stem="r30"), ZL)
    _, u = make_wcs(n, p, 30.0)
    np.testing.assert_allclose(Lr.meta.jacobian, u * p, atol=1e-12)
    rng = hrandom.rng(5)
    x, y = rng.uniform(-24, 24, 1500), rng.uniform(-24, 24, 1500)  # inside both (rotated half-width >= 35")
    x[:150], y[:150] = rng.uniform(2, 13, 150), rng.uniform(-9, 1, 150)
    te, tn = (np.asarray(a) for a in sis.deflection_arcsec(x, y))
    e0 = [np.abs(np.asarray(a) - t) for a, t in zip(L0.deflection_arcsec(x, y), (te, tn))]
    er = [np.abs(np.asarray(a) - t) for a, t in zip(Lr.deflection_arcsec(x, y), (te, tn))]
    bounds = bilinear_bound(sis, x, y, p, rotated=True)
    for k in range(2):
        assert np.all(er[k] <= 1.02 * bounds[k] + 1e-12)
        assert np.all(e0[k] <= 1.02 * bounds[k] + 1e-12)
    d = np.hypot(*(np.asarray(a) - np.asarray(b) for a, b in zip(Lr.deflection_arcsec(x, y), L0.deflection_arcsec(x, y))))
    assert d.max() < 0.2
    # pixel centres of the rotated grid are exact
    jj, ii = np.mgrid[0:n:10, 0:n:10].astype(float)
    xc, yc = Lr.frame.to_offsets(*wr.all_pix2world(ii.ravel(), jj.ravel(), 0))
    t = sis.deflection_arcsec(xc, yc)
    np.testing.assert_allclose(np.asarray(Lr.deflection_arcsec(xc, yc)), np.asarray(t), atol=1e-9)


# ------------------------------------------------------------------------------------------
# writing: derived products, naming, re-centred grids, pair finding
# ------------------------------------------------------------------------------------------
def _grid_offsets(n, p, ny=None):
    ny = n if ny is None else ny
    jj, ii = np.mgrid[0:ny, 0:n].astype(float)
    return -(ii - (n - 1) / 2) * p, (jj - (ny - 1) / 2) * p


def test_written_headers_and_pixels_product(written):
    _, f = written
    with fits.open(f["x-arcsec-deflect"]) as h:
        hd = h[0].header
        assert hd["BUNIT"] == "arcsec" and hd["DLSDS"] == 1.0 and hd["ZLENS"] == ZL
        assert hd["PIXSCALE"] == 0.5 and hd["HLMODEL"] == "cored-sis" and hd["CDELT1"] < 0
        ax = h[0].data
    with fits.open(f["x-pixels-deflect"]) as h:
        np.testing.assert_allclose(h[0].data, ax / 0.5, rtol=1e-15)
        assert h[0].header["BUNIT"] == "pixel"


def test_derived_products_finite_difference(written, sis):
    _, f = written
    x, y = _grid_offsets(160, 0.5)
    k, g1, g2 = sis.kappa_gamma(x, y)
    kf, g1f, g2f, gf = (fits.getdata(f[p]) for p in ("kappa", "gamma1", "gamma2", "gamma"))
    np.testing.assert_allclose(gf, np.hypot(g1f, g2f))
    # second-order central differences: |f'_num - f'| <= h^2/6 max|f'''| on [t - h, t + h];
    # per inner grid point, with the third derivatives of the analytic lens (autodiff) sampled there
    h = 0.5
    assert 0.1 < np.max(np.abs(kf - k)[1:-1, 1:-1]) < 0.2
    sub = (slice(1, -1, 2), slice(1, -1, 2))  # every other inner point (speed)
    x, y, k, g1, g2 = (a[sub].ravel() for a in (x, y, k, g1, g2))
    kf, g1f, g2f = (a[sub].ravel() for a in (kf, g1f, g2f))

    def third(c, axis):  # h^2/6 max |d^3 alpha_c / d theta_axis^3| over 5 samples of [t - h, t + h]
        d3 = jax.vmap(jax.jacfwd(jax.hessian(lambda p: sis.deflection_arcsec(p[0], p[1])[c])))
        out = np.zeros(x.size)
        for o in np.linspace(-h, h, 5):
            pts = jnp.stack([x + (o if axis == 0 else 0.0), y + (o if axis == 1 else 0.0)], -1)
            out = np.maximum(out, np.abs(np.asarray(d3(pts))[:, axis, axis, axis]))
        return h * h / 6 * out

    exx, eyy, exy, eyx = third(0, 0), third(1, 1), third(0, 1), third(1, 0)
    bound_k = 0.5 * (exx + eyy)
    bound_g2 = 0.5 * (exy + eyx)
    assert np.all(np.abs(kf - k) <= 1.02 * bound_k + 1e-12)
    assert np.all(np.abs(g1f - g1) <= 1.02 * bound_k + 1e-12)
    assert np.all(np.abs(g2f + g2) <= 1.02 * bound_g2 + 1e-12)  # pixel-axis frame: gamma2 flips sign
    # measured: max |kappa error| = 0.145 at the core (kappa = b/s = 5 there, i.e. 3 %), h = 0.5", s = 2"
    with fits.open(f["kappa"]) as h:
        assert h[0].header["DERIVS"] == "finite-difference"


def test_derived_products_autodiff_and_magnification(tmp_path, sis):
    f = write_hff_maps(sis, tmp_path, "ad", 0.5, nx=61, ny=41, products=("kappa", "gamma1", "gamma2", "gamma"),
                       z_magnif=[2, 1.5], derivatives="autodiff")
    assert f["z1p5-magnif"].name == "ad_z1p5-magnif.fits" and "z02-magnif" in f
    jj, ii = np.mgrid[0:41, 0:61].astype(float)
    x, y = -(ii - 30) * 0.5, (jj - 20) * 0.5
    k, g1, g2 = sis.kappa_gamma(x, y)
    np.testing.assert_allclose(fits.getdata(f["kappa"]), k, atol=1e-12)
    np.testing.assert_allclose(fits.getdata(f["gamma1"]), g1, atol=1e-12)
    np.testing.assert_allclose(fits.getdata(f["gamma2"]), -g2, atol=1e-12)
    # NE of the lens centre (dx > 0, dy > 0): internal gamma2 < 0, file (x West) gamma2 > 0
    j, i = 20 + 10, 30 - 20  # y = +5", x = +10" East
    assert g2[j, i] < 0 < fits.getdata(f["gamma2"])[j, i]
    e = float(default_cosmology().lens_efficiency(ZL, 2.0))
    mu = 1 / ((1 - e * k) ** 2 - e**2 * (g1**2 + g2**2))
    np.testing.assert_allclose(fits.getdata(f["z02-magnif"]), mu, rtol=1e-10)
    with fits.open(f["z02-magnif"]) as h:
        assert h[0].header["ZSOURCE"] == 2.0 and abs(h[0].header["LENSEFF"] - e) < 1e-12


def test_hlsp_names_find_pair_and_recentred_grid(tmp_path, sis):
    # a grid centred 20" North-East of the model's frame, HFF file names, float32
    ra_c, dec_c = sis.frame.to_radec(14.0, 14.0)
    f = write_hff_maps(sis, tmp_path, None, 0.5, 60.0, centre=(float(ra_c), float(dec_c)), cluster="abell370",
                       team="test", version="v1", dtype="float32")
    assert f["x-arcsec-deflect"].name == "hlsp_frontier_model_abell370_test_v1_x-arcsec-deflect.fits"
    with pytest.raises(FileFormatError, match="exists"):
        write_hff_maps(sis, tmp_path, None, 0.5, 60.0, centre=(float(ra_c), float(dec_c)), cluster="abell370",
                       team="test", version="v1")
    xp, yp, unit = find_hff_pair(tmp_path, "hlsp_frontier_model_abell370_test")
    assert (Path(xp), Path(yp), unit) == (f["x-arcsec-deflect"], f["y-arcsec-deflect"], "arcsec")
    assert find_hff_pair(f"{xp},{yp}")[:2] == (xp, yp)
    assert find_hff_pair(xp)[1] == yp
    with pytest.raises(FileFormatError, match="no '\\*x-arcsec-deflect"):
        find_hff_pair(tmp_path, "macs0416")
    # read back in the model's frame: matches the analytic lens to interpolation (+ float32) error
    L = open_hff_lens(tmp_path, ZL, prefix="hlsp_frontier_model_abell370", frame=sis.frame)
    assert L.name == "hlsp_frontier_model_abell370_test_v1"
    rng = hrandom.rng(6)
    x, y = rng.uniform(-14, 42, 800), rng.uniform(-14, 42, 800)
    x, y = x[np.asarray(L.inside(x, y))], y[np.asarray(L.inside(x, y))]
    te, tn = (np.asarray(a) for a in sis.deflection_arcsec(x, y))
    be, bn = bilinear_bound(sis, x, y, 0.5)
    ae, an = (np.asarray(a) for a in L.deflection_arcsec(x, y))
    assert np.all(np.abs(ae - te) <= 1.02 * be + 1e-5)  # 1e-5: float32 storage of |alpha| <= 10"
    assert np.all(np.abs(an - tn) <= 1.02 * bn + 1e-5)


def test_reexport_of_a_map_model(tmp_path, maplens):
    f = write_hff_maps(maplens, tmp_path, "re", 0.5, nx=40, ny=30)
    L2 = read_hff_maps(f["x-arcsec-deflect"], f["y-arcsec-deflect"], ZL)
    x, y = _grid_offsets(40, 0.5, ny=30)
    np.testing.assert_allclose(np.asarray(L2.deflection_arcsec(x, y)), np.asarray(maplens.deflection_arcsec(x, y)),
                               atol=1e-12)
    with pytest.raises(FootprintError):
        write_hff_maps(maplens, tmp_path, "toolarge", 0.5, 100.0)


def test_with_frame_consistent(maplens, sis):
    fr = SkyFrame(*map(float, maplens.frame.to_radec(10.0, -5.0)))
    L2 = maplens.with_frame(fr)
    rng = hrandom.rng(7)
    x, y = rng.uniform(-30, 30, 200), rng.uniform(-30, 30, 200)
    ra, dec = maplens.frame.to_radec(x, y)
    x2, y2 = fr.to_offsets(ra, dec)
    # deflection vectors differ between the two tangent planes (rotation ~ d sin(Dec) / R ~ 3e-5 rad
    # here, 3e-4" on 10"), the sources on the sky do not
    b1 = maplens.frame.to_radec(*(np.asarray(b) for b in maplens.source_positions(x, y, ZS)))
    b2 = fr.to_radec(*(np.asarray(b) for b in L2.source_positions(x2, y2, ZS)))
    # expected: the central-Jacobian approximation, ~|alpha| d r / R^2 = 10 * 11 * 30 / 206265^2 ~ 1e-7"
    assert np.max(sep_arcsec(*b1, *b2)) < 1e-6
    a1 = np.hypot(*maplens.deflection_arcsec(x, y))
    a2 = np.hypot(*L2.deflection_arcsec(x2, y2))
    np.testing.assert_allclose(a2, a1, atol=1e-8)



@pytest.mark.slow
def test_large_float32_map_memmap(tmp_path):
    """A 3000^2 float32 pair (36 MB each, as cats_v4) reads and interpolates."""
    import time

    n, p = 3000, 0.2
    w, _ = make_wcs(n, p)
    jj, ii = np.mgrid[0:n, 0:n].astype(np.float32)
    ax = ((ii - 1500) * 1e-3).astype(">f4")
    ay = ((jj - 1500) * 2e-3).astype(">f4")
    paths = write_pair(tmp_path, ax, ay, w, stem="big")
    del jj, ii
    t0 = time.perf_counter()
    L = read_hff_maps(*paths, ZL)
    t_read = time.perf_counter() - t0
    rng = hrandom.rng(8)
    x, y = rng.uniform(-290, 290, 10**6), rng.uniform(-290, 290, 10**6)
    ae, an = L.deflection_arcsec(x, y)
    # linear maps are interpolated exactly: alpha_x(file) = (i - 1500) 1e-3 with i = 1499.5 - x/p
    np.testing.assert_allclose(np.asarray(ae), -((1499.5 - x / p) - 1500) * 1e-3, atol=1e-6)
    np.testing.assert_allclose(np.asarray(an), ((1499.5 + y / p) - 1500) * 2e-3, atol=1e-6)
    assert t_read < 30


def test_non_tan_wcs_uses_fitted_projective_map(tmp_path, sis):
    n, p = 81, 0.5
    w, _ = make_wcs(n, p)
    w.wcs.ctype = ["RA---SIN", "DEC--SIN"]
    jj, ii = np.mgrid[0:n, 0:n].astype(float)
    fr = SkyFrame(RA0, DEC0)
    xi, eta = fr.to_offsets(*w.all_pix2world(ii, jj, 0))
    ae, an = (np.asarray(a) for a in sis.deflection_arcsec(xi, eta))
    L = read_hff_maps(*write_pair(tmp_path, -ae, an, w, stem="sin"), ZL, frame="centre")
    assert L.meta.wcs_fit_error_pix < 1e-6  # SIN and TAN differ at O(r^3/R^2) over 40"
    x, y = xi[::9, ::9].ravel(), eta[::9, ::9].ravel()
    np.testing.assert_allclose(np.asarray(L.deflection_arcsec(x, y)), np.asarray(sis.deflection_arcsec(x, y)),
                               atol=1e-6)


def test_write_argument_errors(tmp_path, sis):
    with pytest.raises(InputError, match="unknown product"):
        write_hff_maps(sis, tmp_path, "e", 0.5, 10.0, products=("potential",))
    with pytest.raises(InputError, match="prefix"):
        write_hff_maps(sis, tmp_path, None, 0.5, 10.0)
    with pytest.raises(InputError, match="cluster, team and version"):
        write_hff_maps(sis, tmp_path, None, 0.5, 10.0, cluster="abell370")
    with pytest.raises(InputError, match="size_arcsec"):
        write_hff_maps(sis, tmp_path, "e", 0.5)
    with pytest.raises(InputError, match="pixel_arcsec"):
        write_hff_maps(sis, tmp_path, "e", -0.5, 10.0)
