"""The 21-cm line from the rays (hilens_infer.raytrace.spectrum): flux conservation against mu_HI x S_HI, the
unlensed profile against KinMS and against the analytic double horn, the exact channel integration, statistics."""
import math

import hilens_infer  # noqa: F401  (x64 before any array is built)

import numpy as np
import pytest
from scipy.stats import norm

from hilens_infer.cosmology import PLANCK15
from hilens_infer.hi.kinematics import DiskKinematics, disk_kinematics
from hilens_infer.lens import profiles as P
from hilens_infer.raytrace import GridSettings, magnify_hi_disk
from hilens_infer.raytrace.spectrum import (bin_line, channel_grid, channels_from_velocity_edges, hi_disk_spectrum,
                                            intrinsic_profile, profile_statistics)
from lens_doubles import KernelLens  # tests/lens_doubles.py

Z = 0.725
NOLENS = KernelLens(())
SIE_SHEAR = KernelLens(((P.sie_deflection, dict(x0=0.0, y0=0.0, theta_e=30.0, q=0.7, phi_rad=0.7, s_arcsec=1.0)),
                        (P.shear_deflection, dict(x0=0.0, y0=0.0, gamma1=0.03, gamma2=0.02))),
                       z_lens=0.375, efficiency=float(PLANCK15.lens_efficiency(0.375, Z)))
SETTINGS = GridSettings(search_half_size_arcsec=90)
#: KinMS cloudlets: Poisson noise ~ 1/sqrt(N) per channel (the agreement test measures it, see below)
NSAMPS = 4e6


def test_bin_line_is_exact_gaussian_channel_integral():
    rng = np.random.default_rng(3)
    edges = np.linspace(-300.0, 300.0, 61)
    v = rng.uniform(-200, 200, 500)
    f = rng.uniform(0.5, 2.0, 500)
    got = bin_line(v, f, 11.7, edges)
    ref = (f[:, None] * (norm.cdf(edges[None, 1:], v[:, None], 11.7) - norm.cdf(edges[None, :-1], v[:, None], 11.7))
           ).sum(0)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * f.sum())
    assert got.sum() == pytest.approx(f.sum(), rel=1e-14)
    # zero dispersion: each point lands whole in its channel
    got0 = bin_line(v, f, 0.0, edges)
    np.testing.assert_allclose(got0, np.histogram(v, edges, weights=f)[0], rtol=0, atol=1e-12)


def test_gaussian_profile_statistics():
    edges = np.linspace(-200.0, 200.0, 401)
    u = 0.5 * (edges[1:] + edges[:-1])
    prof = bin_line([15.0], [1.0], 20.0, edges)
    st = profile_statistics(u, prof)
    assert st.w50_kms == pytest.approx(2 * math.sqrt(2 * math.log(2)) * 20.0, abs=0.05)
    assert st.w20_kms == pytest.approx(2 * math.sqrt(2 * math.log(5)) * 20.0, abs=0.05)
    assert st.centroid_kms == pytest.approx(15.0, abs=1e-9)
    assert st.v50_kms == pytest.approx(15.0, abs=1e-6)
    assert st.flux_asymmetry == pytest.approx(1.0, abs=1e-6)
    assert st.peak_asymmetry == pytest.approx(1.0, abs=1e-3)


@pytest.fixture(scope="module")
def lensed_disk():
    # a disk straddling the SIE's tangential caustic near its cusp (mu ~ 10-40: one horn boosted)
    x, y = 2.0 * np.cos(0.7), 2.0 * np.sin(0.7)
    res = magnify_hi_disk(SIE_SHEAR, x, y, Z, 9.5, 60.0, 40.0, settings=SETTINGS)
    kin = disk_kinematics(9.5, 9.9, res.r_d_kpc)
    return res, kin, hi_disk_spectrum(res, kin, channel_kms=10.0)


def test_lensed_line_integral_is_mu_times_flux(lensed_disk):
    res, kin, sp = lensed_disk
    ch = sp.channels
    assert np.allclose(ch.width_hz, ch.width_hz[0], rtol=1e-9)
    # integral of the lensed profile: sum of flux density x channel width (Hz) = today's mu_HI x S_HI
    lensed_integral = float(np.sum(sp.lensed.flux_density_jy * ch.width_hz))
    s_hi = 10**9.5 * res.flux_per_mass
    assert lensed_integral == pytest.approx(res.mu * s_hi, rel=1e-4)
    assert lensed_integral == pytest.approx(res.flux_jyhz, rel=1e-10)   # the same rays: rounding only
    assert sp.intrinsic.total_jyhz == pytest.approx(s_hi, rel=1e-9)
    assert sp.mu == pytest.approx(res.mu, rel=1e-9)
    # the lens reshapes the line: mu(v) varies across the channels, and the statistics are finite
    mu_v = sp.mu_channel[np.isfinite(sp.mu_channel)]
    assert mu_v.max() / mu_v.min() > 1.5
    st = sp.lensed.statistics()
    assert all(np.isfinite(v) for v in st.to_dict().values())
    cols = sp.to_columns()
    assert {"freq_mhz", "velocity_kms", "flux_intrinsic_jy", "flux_lensed_jy", "mu"} <= set(cols)
    assert np.sum(cols["flux_lensed_jy"]) * ch.width_hz[0] == pytest.approx(res.flux_jyhz, rel=1e-8)
    # the systemic channel is at the observed frequency nu_HI / (1 + z)
    from hilens_infer.constants import NU_HI_MHZ
    assert ch.freq_mhz[ch.n // 2] == pytest.approx(NU_HI_MHZ / (1 + Z), rel=1e-14)


def test_no_lens_lensed_profile_is_the_intrinsic_profile():
    st = GridSettings(pixel_arcsec=0.1, supersample=2, tail_fraction=1e-7, search_half_size_arcsec=40)
    res = magnify_hi_disk(NOLENS, 3.0, 1.0, Z, 9.8, 60.0, 30.0, settings=st)
    kin = disk_kinematics(9.8, 10.2, res.r_d_kpc)
    sp = hi_disk_spectrum(res, kin, channel_kms=10.0)
    peak = sp.intrinsic.flux_jyhz.max()
    np.testing.assert_allclose(sp.lensed.flux_jyhz, sp.intrinsic.flux_jyhz, rtol=0, atol=2e-3 * peak)
    assert sp.lensed.statistics().w50_kms == pytest.approx(sp.intrinsic.statistics().w50_kms, abs=2.0)


def test_flat_rotation_curve_double_horn_edges():
    """Flat rotation curve, no dispersion: dF/dv of a ring is (1/pi) / sqrt((V sin i)^2 - v^2), so the fraction in
    [a, b] is [arcsin(b / V sin i) - arcsin(a / V sin i)] / pi and the horns' edges sit at +-V sin i."""
    res = magnify_hi_disk(NOLENS, 0.0, 0.0, Z, 9.5, 50.0, 10.0,
                          settings=GridSettings(pixel_arcsec=0.2, search_half_size_arcsec=40))
    p = res.params
    kpa = res.r_d_kpc / float(p["r_d_arcsec"])
    v_flat, inc = 180.0, math.radians(50.0)
    # Polyex with alpha = 0 and r_PE = 1e-4 r_d: flat at V_flat beyond ~1e-3 r_d (a mass fraction ~1e-6 inside)
    kin = DiskKinematics(v_flat_kms=v_flat, r_turn_kpc=1e-4 * res.r_d_kpc, sigma_kms=0.0, curve="polyex")
    dv = 5.0
    edges = (np.arange(-50, 51) - 0.5) * dv
    ch = channels_from_velocity_edges(Z, edges)
    prof = intrinsic_profile(p, kin, kpa, ch, res.flux_per_mass, n_radius=128, n_phi=16384)
    vs = v_flat * math.sin(inc)
    a = np.clip(edges[:-1] / vs, -1, 1)
    b = np.clip(edges[1:] / vs, -1, 1)
    ref = (np.arcsin(b) - np.arcsin(a)) / np.pi * prof.total_jyhz
    np.testing.assert_allclose(prof.flux_jyhz, ref, rtol=0, atol=2e-3 * ref.max())
    # no flux beyond the horns' edges; the 50 % and 20 % edges (v50 -+ W/2) within one channel of -+V sin i
    outside = np.abs(ch.u_kms) > vs + dv
    assert prof.flux_jyhz[outside].sum() < 1e-6 * prof.total_jyhz
    s = prof.statistics()
    assert abs(s.v50_kms) < 1e-2
    for w in (s.w50_kms, s.w20_kms):
        assert abs(s.v50_kms + 0.5 * w - vs) < dv and abs(s.v50_kms - 0.5 * w + vs) < dv


def test_channel_grid_covers_the_requested_band():
    ch = channel_grid(Z, 10.0, 400.0)
    assert ch.n % 2 == 1
    assert ch.u_edges_kms[0] < -400.0 and ch.u_edges_kms[-1] > 400.0
    assert np.all(np.diff(ch.u_edges_kms) > 0)


def test_unlensed_profile_against_kinms():
    """KinMS (Davis et al. 2013) Monte-Carlo cloudlets of the same surface density, rotation curve, inclination and
    dispersion, summed over the sky: channel fluxes within 1 % of the peak, W50 within one channel."""
    kinms = pytest.importorskip("kinms")
    from hilens_infer.hi.disk import sigma_hi_msun_per_kpc2

    inc_deg, log_mhi = 60.0, 9.5
    res = magnify_hi_disk(NOLENS, 0.0, 0.0, Z, log_mhi, inc_deg, 0.0,
                          settings=GridSettings(pixel_arcsec=0.2, search_half_size_arcsec=40))
    p = res.params
    kpa = res.r_d_kpc / float(p["r_d_arcsec"])
    kin = disk_kinematics(log_mhi, 9.9, res.r_d_kpc)
    dv, nv = 10.0, 60
    edges = (np.arange(nv + 1) - nv / 2 - 0.5) * dv   # KinMS's channels: centres (k - nv/2) dv
    ch = channels_from_velocity_edges(Z, edges)
    ours = intrinsic_profile(p, kin, kpa, ch, res.flux_per_mass).flux_jyhz

    rd_arc = float(p["r_d_arcsec"])
    sb_rad = np.linspace(0.0, 15.0 * rd_arc, 6001)
    sb = np.asarray(sigma_hi_msun_per_kpc2(sb_rad * kpa, log_mhi, float(p["r_c"]), res.r_d_kpc))
    vel = np.asarray(kin.rotation_speed(sb_rad * kpa))
    size = 2.0 * 15.0 * rd_arc + 2.0
    cell = rd_arc / 4.0
    model = kinms.KinMS(size, size, nv * dv, cell, dv, [cell, cell, 0.0], nSamps=int(NSAMPS), cleanOut=True,
                        fixSeed=True)
    cube = model.model_cube(inc_deg, 0.0, gasSigma=kin.sigma_kms, sbProf=sb, sbRad=sb_rad, velProf=vel,
                            velRad=sb_rad, intFlux=1.0)
    theirs = np.asarray(cube).sum(axis=(0, 1))
    theirs = theirs / theirs.sum()
    ours_n = ours / ours.sum()
    dev = np.max(np.abs(theirs - ours_n)) / ours_n.max()
    print(f"KinMS: max |channel difference| = {dev:.2e} of the peak")
    assert dev < 0.01
    u = 0.5 * (edges[1:] + edges[:-1])
    w_ours = profile_statistics(u, ours_n).w50_kms
    w_theirs = profile_statistics(u, theirs).w50_kms
    print(f"W50 ours {w_ours:.2f} KinMS {w_theirs:.2f} km/s")
    assert abs(w_ours - w_theirs) < dv


@pytest.mark.parametrize("beam", [None, (3.0, 2.0, 30.0)])
def test_lensed_cube_fits_is_read_by_spectral_cube_and_radio_beam(lensed_disk, tmp_path, beam):
    SpectralCube = pytest.importorskip("spectral_cube").SpectralCube
    Beam = pytest.importorskip("radio_beam").Beam
    import astropy.units as u
    from astropy.io import fits
    from hilens_infer.raytrace.spectrum import lensed_cube, write_lensed_cube

    res, kin, sp = lensed_disk
    cube, _ = lensed_cube(res, kin, sp.channels)
    # per-channel sums of the cube are the lensed profile
    np.testing.assert_allclose(cube.sum(axis=(1, 2)), sp.lensed.flux_density_jy, rtol=1e-9,
                               atol=1e-12 * sp.lensed.flux_density_jy.max())
    path = tmp_path / "cube.fits"
    write_lensed_cube(path, res, kin, sp.channels, beam_arcsec=beam)
    sc = SpectralCube.read(path)
    assert sc.spectral_axis.unit.is_equivalent(u.Hz)
    np.testing.assert_allclose(sc.spectral_axis.to_value(u.MHz), sp.channels.freq_mhz, rtol=1e-12)
    hdr = fits.getheader(path)
    if beam is None:
        assert hdr["BUNIT"] == "Jy/pixel"
    else:
        b = Beam.from_fits_header(hdr)
        assert b.major.to_value(u.arcsec) == pytest.approx(3.0) and b.minor.to_value(u.arcsec) == pytest.approx(2.0)
        assert b.pa.to_value(u.deg) == pytest.approx(30.0)
        assert sc.unit == u.Jy / u.beam
        # Jy/beam summed over pixels / beam area in pixels = Jy per channel (flux kept by the convolution)
        beam_pix = (b.sr / (res.grid.pixel_arcsec * u.arcsec) ** 2).decompose().value
        data = fits.getdata(path)
        np.testing.assert_allclose(data.sum(axis=(1, 2)) / beam_pix, sp.lensed.flux_density_jy, rtol=1e-6,
                                   atol=1e-6 * sp.lensed.flux_density_jy.max())


def test_cli_magnify_writes_spectrum_and_cube(tmp_path, capsys):
    """``hilens magnify --spectrum --cube --beam``: the CSV's columns as documented, its lensed flux densities times
    the channel widths summing to the ``flux_jyhz`` the JSON prints (the same rays: to 1e-9), the line's mu equal to
    mu_HI, and a cube in Jy/beam whose header carries the beam; option errors named before any tracing."""
    import csv
    import json
    import re

    from astropy.io import fits

    from hilens_infer.cli import main
    from hilens_infer.workflows.magnify import SPECTRUM_COLUMNS

    spec, cube = tmp_path / "line.csv", tmp_path / "cube.fits"
    argv = ["magnify", "--lens", "demo-cluster", "--source-ra", "39.9720", "--source-dec", "-1.5830", "--z", "0.725",
            "--log-mhi", "9.5", "--inc", "60", "--pa", "30", "--pixel", "0.2", "--log-mstar", "10.0"]
    assert main(argv + ["--spectrum", str(spec), "--cube", str(cube), "--beam", "1.5,1.0,30", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    with open(spec) as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == SPECTRUM_COLUMNS and len(rows) == out["line"]["n_channels"]
    lensed = sum(float(r["flux_lensed_jy"]) * float(r["channel_width_hz"]) for r in rows)
    assert lensed == pytest.approx(out["flux_jyhz"], rel=1e-9)
    assert out["line"]["mu_line"] == pytest.approx(out["mu"], rel=1e-4)
    assert 100.0 < out["line"]["intrinsic"]["w50_kms"] < 600.0
    hdr = fits.getheader(cube)
    assert hdr["BUNIT"] == "Jy/beam" and hdr["BMAJ"] == pytest.approx(1.5 / 3600.0)
    for bad, pat in ((["--spectrum", str(tmp_path / "a.csv"), "--log-mstar", "10", "--vflat", "200"], "exactly one"),
                     (["--beam", "1.0"], "give --spectrum and/or --cube"),
                     (["--cube", str(tmp_path / "b.fits"), "--vflat", "200", "--beam", "1,2"], r"--beam BMIN must lie")):
        args = [a for a in argv if a not in ("--log-mstar", "10.0")] + bad
        assert main(args) == 2
        err = capsys.readouterr().err
        assert re.search(pat, err), err


def test_plot_line_profiles_draws_what_it_is_given(lensed_disk):
    """``plots.plot_line_profiles``: the intrinsic profile scaled by the line's mu and one lensed step curve per
    spectrum in the upper panel (in mJy), mu(v) only where the intrinsic line exceeds 1 % of
    its peak, each total mu as a level line."""
    import matplotlib.pyplot as plt

    from hilens_infer.plots import plot_line_profiles

    _, _, sp = lensed_disk
    fig = plot_line_profiles({"sie+shear": sp}, title="t")
    ax_f, ax_mu = fig.axes
    assert len(ax_f.lines) == 2
    np.testing.assert_allclose(ax_f.lines[1].get_ydata(), 1e3 * sp.lensed.flux_density_jy)
    np.testing.assert_allclose(ax_f.lines[0].get_ydata(), 1e3 * sp.mu * sp.intrinsic.flux_density_jy)
    mu_line = ax_mu.lines[0].get_ydata()
    fi = sp.intrinsic.flux_density_jy
    assert np.all(np.isnan(mu_line[fi <= 0.01 * fi.max()])) and np.all(np.isfinite(mu_line[fi > 0.01 * fi.max()]))
    assert ax_mu.lines[1].get_ydata()[0] == pytest.approx(sp.mu)
    plt.close(fig)
