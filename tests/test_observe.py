"""Tests for hilens_infer.observe and the ``hilens obstime`` command (METHOD.md "Observing time (MeerKAT)")."""
import argparse
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from hilens_infer.cli import obstime as cli_obstime
from hilens_infer.errors import InputError
from hilens_infer.observe import (
    MEERKAT_L,
    MEERKAT_L_TSYS_ETA_K,
    MEERKAT_UHF,
    galaxy_area_arcsec2,
    get_band,
    meerkat_sefd_model_jy,
    observing_time_hours,
    sefd_from_tsys_eta_jy,
)

BASE = dict(flux_jyhz=10.0, z=0.0, sefd_jy=400.0, snr=5.0, width_kms=200.0, antennas=60, weight_ratio=0.8)


# ---- the formula ------------------------------------------------------------------------------------
def test_hand_computation():
    # z = 0: nu_obs = 1420.405751768 MHz; dnu = 1420.405751768e6 Hz * 200 / 299792.458 = 947592.718 Hz
    # tau = (5 * 400 / (0.8 * 10))^2 * dnu / (2 * 60 * 59) = 62500 * 947592.718 / 7080 = 8.365049e6 s
    r = observing_time_hours(**BASE)
    assert r.nu_obs_mhz == pytest.approx(1420.405751768, rel=1e-12)
    assert r.dnu_hz == pytest.approx(947592.718, rel=1e-8)
    assert r.seconds == pytest.approx(8.365049e6, rel=1e-6)
    assert r.hours == pytest.approx(2323.6246, rel=1e-6)
    assert r.resolution_factor == 1.0 and r.point_source_hours == r.hours
    # a resolved source with A_gal = A_beam doubles it
    r2 = observing_time_hours(**BASE, galaxy_area_arcsec2=50.0, beam_area_arcsec2=50.0)
    assert r2.seconds == pytest.approx(2 * 8.365049e6, rel=1e-6)


def test_units_seconds_from_si_radiometer():
    """tau from the per-channel radiometer equation in SI units gives the same seconds (dimension check)."""
    r = observing_time_hours(**BASE)
    # sigma_S [W m^-2 Hz^-1] = SEFD / (w sqrt(2 N(N-1) dnu tau)); sigma_int = sigma_S dnu [W m^-2]
    sefd_si = 400.0e-26
    s_si = 10.0e-26                     # Jy Hz -> W m^-2
    sigma_int = sefd_si / (0.8 * math.sqrt(2 * 60 * 59 * r.dnu_hz * r.seconds)) * r.dnu_hz
    assert s_si / sigma_int == pytest.approx(5.0, rel=1e-12)


@pytest.mark.parametrize("factor", [0.5, 2.0, 3.0])
def test_scaling_snr_squared(factor):
    a = observing_time_hours(**BASE).seconds
    b = observing_time_hours(**{**BASE, "snr": 5.0 * factor}).seconds
    assert b / a == pytest.approx(factor**2, rel=1e-12)


@pytest.mark.parametrize("factor", [0.5, 2.0, 10.0])
def test_scaling_flux_inverse_square(factor):
    a = observing_time_hours(**BASE).seconds
    b = observing_time_hours(**{**BASE, "flux_jyhz": 10.0 * factor}).seconds
    assert b / a == pytest.approx(factor**-2, rel=1e-12)


@pytest.mark.parametrize("n", [2, 16, 58, 64, 197])
def test_scaling_baselines(n):
    a = observing_time_hours(**BASE).seconds
    b = observing_time_hours(**{**BASE, "antennas": n}).seconds
    assert b / a == pytest.approx(60 * 59 / (n * (n - 1)), rel=1e-12)


@pytest.mark.parametrize("a_gal", [0.0, 10.0, 84.0, 1000.0])
def test_scaling_resolution(a_gal):
    a = observing_time_hours(**BASE).seconds
    b = observing_time_hours(**BASE, galaxy_area_arcsec2=a_gal, beam_area_arcsec2=84.0)
    assert b.seconds / a == pytest.approx(1 + a_gal / 84.0, rel=1e-12)
    assert b.resolution_factor == pytest.approx(1 + a_gal / 84.0, rel=1e-12)
    assert b.point_source_hours == pytest.approx(a / 3600.0, rel=1e-12)


def test_scaling_width_and_weights():
    a = observing_time_hours(**BASE).seconds
    assert observing_time_hours(**{**BASE, "width_kms": 400.0}).seconds / a == pytest.approx(2.0, rel=1e-12)
    assert observing_time_hours(**{**BASE, "weight_ratio": 1.0}).seconds / a == pytest.approx(0.64, rel=1e-12)
    assert observing_time_hours(**{**BASE, "sefd_jy": 800.0}).seconds / a == pytest.approx(4.0, rel=1e-12)


# ---- presets ----------------------------------------------------------------------------------------
def test_uhf_selected_for_great_arc_redshift():
    r = observing_time_hours(flux_jyhz=20.0, z=0.725, band="uhf")
    assert r.nu_obs_mhz == pytest.approx(1420.405751768 / 1.725, rel=1e-12)
    assert r.nu_obs_mhz == pytest.approx(823.42, abs=0.01)
    assert r.band == "uhf"
    # the band's SEFD at nu_obs: the model evaluated directly, within interpolation error of the 5 MHz grid
    assert r.sefd_jy == pytest.approx(float(meerkat_sefd_model_jy(r.nu_obs_mhz)), rel=1e-4)
    assert 440.0 < r.sefd_jy < 600.0          # "UHF ~ 500-600 Jy"; 521 Jy at 823 MHz
    assert r.beam_area_arcsec2 == pytest.approx(MEERKAT_UHF.beam_area_arcsec2(r.nu_obs_mhz))
    assert r.notes == ()
    # an explicit SEFD overrides the table but the band still checks the frequency
    r2 = observing_time_hours(flux_jyhz=20.0, z=0.725, band="UHF", sefd_jy=500.0)
    assert r2.sefd_jy == 500.0 and r2.sefd_source == "user"


@pytest.mark.parametrize("band,z", [("l", 0.725), ("uhf", 1.5), ("uhf", 0.3)])
def test_line_outside_band_rejected(band, z):
    nu = 1420.405751768 / (1 + z)
    with pytest.raises(InputError) as e:
        observing_time_hours(flux_jyhz=20.0, z=z, band=band)
    msg = str(e.value)
    b = get_band(band)
    assert repr(b.name) in msg and f"{b.nu_min_mhz:g}-{b.nu_max_mhz:g} MHz" in msg and f"{nu:.3f}" in msg


def test_lband_sefd_from_sarao_table():
    # 2 k_B / (pi 6.75^2 m^2) = 19.291 Jy/K; Tsys/eta = 20.33486544 K at 1407 MHz -> 392.28 Jy
    assert MEERKAT_L.sefd_at(1407.0) == pytest.approx(392.28, rel=1e-4)
    assert float(sefd_from_tsys_eta_jy(1.0)) == pytest.approx(19.2906, rel=1e-4)
    r = observing_time_hours(flux_jyhz=20.0, z=0.0, band="l")       # 1420.4 MHz, between table nodes
    assert 390.0 < r.sefd_jy < 396.0
    # band-edge frequency (z chosen so nu_obs = 870 MHz: inside the band, below the table's 881 MHz and
    # below SARAO's guaranteed 900 MHz): the edge value is held and two notes say so
    r_edge = observing_time_hours(flux_jyhz=20.0, z=1420.405751768 / 870.0 - 1, band="l")
    assert r_edge.sefd_jy == pytest.approx(MEERKAT_L.sefd_jy[0])
    assert len(r_edge.notes) == 2 and "881" in r_edge.notes[0] and "900" in r_edge.notes[1]


def test_uhf_model_against_measured_lband():
    """The UHF preset's model, run at L band, stays within -5 %/+12 % of SARAO's measurement (881-1640 MHz)."""
    f = np.array([p[0] for p in MEERKAT_L_TSYS_ETA_K[:-1]])
    meas = sefd_from_tsys_eta_jy([p[1] for p in MEERKAT_L_TSYS_ETA_K[:-1]])
    ratio = meerkat_sefd_model_jy(f) / meas
    assert np.all(ratio > 0.95) and np.all(ratio < 1.12)


def test_beam_scaling():
    fwhm = MEERKAT_L.beam_fwhm_arcsec(1284.0)
    assert fwhm == pytest.approx(17.4973)
    assert MEERKAT_UHF.beam_fwhm_arcsec(642.0) == pytest.approx(2 * fwhm)
    assert MEERKAT_L.beam_area_arcsec2(1284.0) == pytest.approx(math.pi * fwhm**2 / (4 * math.log(2)))


# ---- bad inputs -------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,value", [
    ("flux_jyhz", 0.0), ("flux_jyhz", -1.0), ("flux_jyhz", float("nan")), ("snr", 0.0), ("snr", -5.0),
    ("width_kms", 0.0), ("antennas", 1), ("antennas", 2.5), ("antennas", True), ("weight_ratio", 0.0),
    ("weight_ratio", 1.2), ("sefd_jy", 0.0), ("z", -0.1), ("z", float("inf")), ("galaxy_area_arcsec2", -1.0),
])
def test_bad_inputs_name_parameter(name, value):
    kw = {**BASE, name: value}
    with pytest.raises(InputError, match=name):
        observing_time_hours(**kw)


def test_bad_combinations():
    with pytest.raises(InputError, match="sefd_jy"):
        observing_time_hours(flux_jyhz=1.0, z=0.5)
    with pytest.raises(InputError, match="beam_area_arcsec2"):
        observing_time_hours(**BASE, galaxy_area_arcsec2=10.0)
    with pytest.raises(InputError, match="beam_area_arcsec2"):
        observing_time_hours(**BASE, galaxy_area_arcsec2=10.0, beam_area_arcsec2=0.0)
    with pytest.raises(InputError, match="band"):
        observing_time_hours(flux_jyhz=1.0, z=0.5, band="ska-b1")
    with pytest.raises(InputError, match="antennas"):
        observing_time_hours(flux_jyhz=1.0, z=0.725, band="uhf", antennas=65)


# ---- lensed image area ------------------------------------------------------------------------------
def _lattice_bound(area_pix):
    # pixels whose centres fall inside an ellipse of area A: the union of their unit squares lies between
    # the ellipse shrunk and grown by half a pixel diagonal, so |N - A| <= pi (sqrt(2) R + 1/2) with R the
    # semi-major axis; for the ellipses below R <= 2 sqrt(A/pi).
    r = 2.0 * math.sqrt(area_pix / math.pi)
    return math.pi * (math.sqrt(2.0) * r + 0.5)


@pytest.mark.parametrize("sx,sy,pix_arcsec", [(8.0, 8.0, 1.0), (12.0, 6.0, 0.25), (5.0, 5.0, 0.5)])
def test_galaxy_area_gaussian(sx, sy, pix_arcsec):
    n = 160
    y, x = np.mgrid[:n, :n] - (n - 1) / 2.0 + 0.3   # off-centre peak
    img = 7.0 * np.exp(-0.5 * ((x / sx) ** 2 + (y / sy) ** 2))
    exact_pix = 2.0 * math.pi * sx * sy * math.log(100.0)   # area where img > 1 % of peak, pixel units
    got = galaxy_area_arcsec2(img, pixel_area_arcsec2=pix_arcsec**2)
    assert got == pytest.approx(exact_pix * pix_arcsec**2, abs=_lattice_bound(exact_pix) * pix_arcsec**2)
    assert abs(got / pix_arcsec**2 - exact_pix) / exact_pix < 0.02   # in practice much better than the bound


def test_galaxy_area_jax_threshold_and_multiple_images():
    y, x = np.mgrid[:100, :100] - 49.5
    g = np.exp(-0.5 * (x**2 + y**2) / 6.0**2)
    img = jnp.asarray(g)
    a1 = galaxy_area_arcsec2(img, 1.0)
    assert a1 == galaxy_area_arcsec2(g, 1.0)
    a10 = galaxy_area_arcsec2(g, 1.0, threshold=0.1)
    assert a10 == pytest.approx(2 * math.pi * 36 * math.log(10.0), abs=_lattice_bound(2 * math.pi * 36 * math.log(10)))
    two = np.concatenate([g, g], axis=1)                 # two identical images: twice the area
    assert galaxy_area_arcsec2(two, 1.0) == 2 * a1


@pytest.mark.parametrize("image,pix,thr,name", [
    (np.zeros((4, 4)), 1.0, 0.01, "peak"), (np.full((3, 3), np.nan), 1.0, 0.01, "image"),
    (np.ones((3, 3)), 0.0, 0.01, "pixel_area_arcsec2"), (np.ones((3, 3)), 1.0, 0.0, "threshold"),
    (np.ones((3, 3)), 1.0, 1.0, "threshold"), (np.zeros((0,)), 1.0, 0.01, "image"),
])
def test_galaxy_area_bad_inputs(image, pix, thr, name):
    with pytest.raises(InputError, match=name):
        galaxy_area_arcsec2(image, pix, threshold=thr)


# ---- CLI --------------------------------------------------------------------------------------------
def _parser():
    p = argparse.ArgumentParser(prog="hilens")
    cli_obstime.register(p.add_subparsers(dest="command"))
    return p


def test_cli_json(capsys):
    args = _parser().parse_args(["obstime", "--flux", "20", "--z", "0.725", "--band", "uhf",
                                 "--galaxy-area", "100", "--snr", "5", "--json"])
    assert args.func is cli_obstime.run
    assert args.func(args) == 0
    d = json.loads(capsys.readouterr().out)
    ref = observing_time_hours(20.0, 0.725, band="uhf", galaxy_area_arcsec2=100.0)
    assert d["hours"] == pytest.approx(ref.hours)
    for key in ("seconds", "flux_jyhz", "z", "nu_obs_mhz", "dnu_hz", "width_kms", "snr", "sefd_jy", "band",
                "antennas", "weight_ratio", "beam_area_arcsec2", "galaxy_area_arcsec2", "resolution_factor"):
        assert key in d
    assert d["band"] == "uhf" and d["flux_jyhz"] == 20.0 and d["antennas"] == 60 and d["galaxy_area_arcsec2"] == 100.0


def test_cli_table_and_errors(capsys):
    p = _parser()
    args = p.parse_args(["obstime", "--flux", "10", "--z", "0", "--sefd", "400"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("hours") and "2323.62" in out and "sefd_jy" in out
    args = p.parse_args(["obstime", "--flux", "20", "--z", "0.725", "--band", "l"])
    assert args.func(args) == 2
    assert "856-1712 MHz" in capsys.readouterr().err
    with pytest.raises(SystemExit):      # --sefd and --band are exclusive; one is required
        p.parse_args(["obstime", "--flux", "20", "--z", "0.725"])
