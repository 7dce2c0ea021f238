"""Flux units (issue 24 item 6): hilens_infer.units.flux_to_jyhz against independent computations (astropy's
Doppler equivalencies and constants), round trips, the errors, and the parsing of ``hilens reconstruct
--flux/--sigma``. No sampler runs here."""
from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
from astropy import constants as const
from astropy import units as u

import hilens_infer  # noqa: F401
from hilens_infer.errors import InputError
from hilens_infer.units import VELOCITY_CONVENTIONS, flux_to_jyhz, jyhz_per_jy_kms, parse_flux

NU_HI = 1420.405751768 * u.MHz  # Hellwig et al. 1970 (METHOD.md truncates it to 1420.405751), written out here


def _dnu_per_dv_astropy(z: float, convention: str) -> float:
    """Hz of observed frequency per km/s of velocity at the line of a source at z, by finite differences of
    astropy's velocity <-> frequency equivalencies (not the package's formula)."""
    dv = 1.0 * u.km / u.s  # central difference: error ~ (dv/c)^2 ~ 1e-11, rounding ~ 1e-16 nu / dnu ~ 3e-11
    if convention == "optical":  # V = c z_obs = c (nu_HI - nu) / nu in the observer frame
        v0 = (const.c * z).to(u.km / u.s)
        f = lambda v: v.to(u.Hz, equivalencies=u.doppler_optical(NU_HI))  # noqa: E731
    elif convention == "radio":  # V = c (nu_HI - nu) / nu_HI
        v0 = (const.c * (1 - 1 / (1 + z))).to(u.km / u.s)
        f = lambda v: v.to(u.Hz, equivalencies=u.doppler_radio(NU_HI))  # noqa: E731
    else:  # source rest frame: a small Doppler shift about the rest frequency, then redshifted by 1/(1+z)
        v0 = 0.0 * u.km / u.s
        f = lambda v: v.to(u.Hz, equivalencies=u.doppler_relativistic(NU_HI)) / (1 + z)  # noqa: E731
    return float(abs((f(v0 + dv) - f(v0 - dv)) / (2 * dv)).to_value(u.Hz / (u.km / u.s)))


@pytest.mark.parametrize("z", [0.0, 0.3, 1.0, 2.5])
@pytest.mark.parametrize("convention", VELOCITY_CONVENTIONS)
def test_velocity_factor_matches_astropy_doppler(z, convention):
    """Jy Hz per Jy km/s = |dnu_obs/dV| at the line, computed by astropy's Doppler equivalencies (finite
    differences): agreement to 1e-9 (the finite difference's error is ~1e-10)."""
    assert jyhz_per_jy_kms(z, convention) == pytest.approx(_dnu_per_dv_astropy(z, convention), rel=1e-9)


def test_velocity_forms_of_the_hi_mass():
    """With M_HI = 49.7 D_L^2 S[Jy Hz] (METHOD.md), the rest-frame velocity gives M = 2.356e5 (1+z)^-1 D_L^2
    S[Jy km/s] and the optical one 2.356e5 (1+z)^-2 D_L^2 S[Jy km/s] (Meyer et al. 2017, PASA 34, e052); the
    radio convention has no z; at z = 0 all three give the classic 2.356e5."""
    for z in (0.0, 0.5, 1.2):
        assert 49.7 * jyhz_per_jy_kms(z, "rest") == pytest.approx(2.3548e5 / (1 + z), rel=2e-4)
        assert 49.7 * jyhz_per_jy_kms(z, "optical") == pytest.approx(2.3548e5 / (1 + z) ** 2, rel=2e-4)
        assert 49.7 * jyhz_per_jy_kms(z, "radio") == pytest.approx(2.3548e5, rel=2e-4)
    # the statement: S[Jy Hz] = S[Jy km/s] nu_obs / c, nu_obs = nu_HI / (1 + z)
    z = 0.8
    nu_obs = (NU_HI / (1 + z)).to_value(u.Hz)
    assert flux_to_jyhz(1.0 * u.Jy * u.km / u.s, z) == pytest.approx(nu_obs / const.c.to_value(u.km / u.s),
                                                                       rel=1e-12)


def test_units_and_round_trips():
    z = 1.1
    # a plain number (or numeric text, or an array) is Jy Hz as it stands
    assert flux_to_jyhz(12.5) == 12.5 and flux_to_jyhz("12.5") == 12.5 and flux_to_jyhz(-3.0) == -3.0
    np.testing.assert_array_equal(flux_to_jyhz([1.0, 2.0]), [1.0, 2.0])
    assert flux_to_jyhz(7.0 * u.Jy * u.Hz) == pytest.approx(7.0, rel=1e-14)
    assert flux_to_jyhz(7.0 * u.mJy * u.MHz) == pytest.approx(7e3, rel=1e-14)
    # energy fluxes: 1 Jy = 1e-26 W m^-2 Hz^-1 (definition)
    assert flux_to_jyhz(3e-20 * u.W / u.m ** 2) == pytest.approx(3e6, rel=1e-14)
    assert flux_to_jyhz("3e-20 W m^-2") == pytest.approx(3e6, rel=1e-14)
    assert flux_to_jyhz("1e-17 erg / (s cm2)") == pytest.approx(1e6, rel=1e-14)
    # Jy Hz -> W m^-2 -> Jy Hz, and Jy Hz -> Jy km/s -> Jy Hz in every convention
    s = 42.0
    assert flux_to_jyhz((s * u.Jy * u.Hz).to(u.W / u.m ** 2)) == pytest.approx(s, rel=1e-14)
    for conv in VELOCITY_CONVENTIONS:
        sv = s / jyhz_per_jy_kms(z, conv) * u.Jy * u.km / u.s
        assert flux_to_jyhz(sv, z, convention=conv) == pytest.approx(s, rel=1e-14)
        assert flux_to_jyhz(sv.to(u.mJy * u.km / u.s), z, convention=conv) == pytest.approx(s, rel=1e-14)
    # mJy km/s is 1e-3 Jy km/s; text and Quantity agree; arrays convert elementwise
    a = flux_to_jyhz("40 mJy km/s", z)
    assert a == pytest.approx(0.04 * jyhz_per_jy_kms(z), rel=1e-14)
    assert flux_to_jyhz(40 * u.mJy * u.km / u.s, z) == pytest.approx(a, rel=1e-14)
    np.testing.assert_allclose(flux_to_jyhz([40.0, 80.0] * u.mJy * u.km / u.s, z), [a, 2 * a], rtol=1e-14)
    # the conventions differ by (1+z) steps
    assert jyhz_per_jy_kms(z, "rest") / jyhz_per_jy_kms(z, "optical") == pytest.approx(1 + z, rel=1e-14)
    assert jyhz_per_jy_kms(z, "radio") / jyhz_per_jy_kms(z, "rest") == pytest.approx(1 + z, rel=1e-14)


def test_bad_units_are_named_errors():
    for bad in ("3 furlong", "3 Jy", "3 km/s", "3 W", "twelve"):
        with pytest.raises(InputError, match=r"--flux: .*accepted: .*Jy Hz.*W m\^-2.*Jy km/s.*mJy km/s"):
            flux_to_jyhz(bad, 1.0, what="--flux")
    with pytest.raises(InputError, match="sigma_jyhz: .*not a flux unit"):
        flux_to_jyhz(3 * u.s, 1.0, what="sigma_jyhz")
    with pytest.raises(InputError, match="needs the source redshift"):
        flux_to_jyhz("3 Jy km/s", what="--flux")
    with pytest.raises(InputError, match="velocity convention must be one of rest, optical, radio"):
        flux_to_jyhz("3 Jy km/s", 1.0, convention="relativistic")
    with pytest.raises(InputError, match="redshift z must be finite"):
        jyhz_per_jy_kms(-1.0)
    assert isinstance(parse_flux("40 mJy km/s"), u.Quantity) and parse_flux(" 5 ") == 5.0


def _parser():
    from hilens_infer.cli import emulate as cli

    ap = argparse.ArgumentParser(prog="hilens")
    cli.register(ap.add_subparsers(dest="cmd"))
    return ap


def test_cli_flux_options_parse_units(capsys):
    ap = _parser()
    base = ["reconstruct", "--emulators", "e.json", "--prior", "loguniform:8,11", "--out", "unused.nc"]
    a = ap.parse_args(base + ["--flux", "40 mJy km/s", "--sigma", "2e-21 W m^-2", "--velocity-convention",
                              "optical"])
    assert a.flux.unit == u.mJy * u.km / u.s and a.flux.value == 40.0
    assert flux_to_jyhz(a.sigma) == pytest.approx(2e5, rel=1e-14) and a.velocity_convention == "optical"
    a = ap.parse_args(base + ["--flux", "12.5", "--sigma", "2"])
    assert a.flux == 12.5 and a.sigma == 2.0 and a.velocity_convention == "rest"
    for opt, val in (("--flux", "3 furlong"), ("--sigma", "3 Jy")):
        args = base + ["--flux", "1", "--sigma", "1"]
        args[args.index(opt) + 1] = val
        with pytest.raises(SystemExit) as exc:
            ap.parse_args(args)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert f"argument {opt}: " in err and "accepted:" in err and "mJy km/s" in err
        assert f"{opt}: {opt}" not in err  # named once
    with pytest.raises(SystemExit):
        ap.parse_args(base + ["--flux", "1", "--sigma", "1", "--velocity-convention", "lsr"])
    assert "invalid choice" in capsys.readouterr().err


def test_source_input_converts_at_the_emulators_redshift():
    """SourceInput (and so reconstruct, reconstruct_many) converts flux and sigma once, at the emulators'
    z_source, and records what was given; plain numbers pass unchanged."""
    from hilens_infer.infer import LogUniformPrior, SourceInput
    from hilens_infer.population import gaussian_emulator

    e = gaussian_emulator(0.5, 0.1, z_source=1.0, name="g")
    prior = LogUniformPrior(8.0, 11.0)
    s = SourceInput([e], "40 mJy km/s", 8 * u.mJy * u.km / u.s, prior, velocity_convention="radio")
    assert s.flux_jyhz == pytest.approx(0.04 * jyhz_per_jy_kms(1.0, "radio"), rel=1e-14)
    assert s.sigma_jyhz == pytest.approx(0.008 * jyhz_per_jy_kms(1.0, "radio"), rel=1e-14)
    assert "flux 40 mJy km/s" in s.flux_input and "sigma 8 " in s.flux_input and "radio" in s.flux_input
    s = SourceInput([e], 12.0, 3.0, prior)
    assert s.flux_jyhz == 12.0 and s.sigma_jyhz == 3.0 and s.flux_input is None
    assert math.isclose(SourceInput([e], "1 Jy km/s", 1.0, prior, z_source=1.0).flux_jyhz, jyhz_per_jy_kms(1.0))


def test_cli_obstime_flux_units(capsys):
    """``hilens obstime --flux`` takes the same forms: 40 mJy km/s at --z gives the Jy Hz of the converter; a bad
    unit exits 2 at parse time naming --flux."""
    import json

    from hilens_infer.cli import obstime as cli

    ap = argparse.ArgumentParser(prog="hilens")
    cli.register(ap.add_subparsers(dest="cmd"))
    a = ap.parse_args(["obstime", "--flux", "40 mJy km/s", "--z", "0.7", "--band", "uhf", "--json",
                       "--velocity-convention", "optical"])
    assert a.func(a) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["flux_jyhz"] == pytest.approx(0.04 * jyhz_per_jy_kms(0.7, "optical"), rel=1e-12)
    with pytest.raises(SystemExit):
        ap.parse_args(["obstime", "--flux", "4 Jy", "--z", "0.7", "--band", "uhf"])
    assert "argument --flux: unit 'Jy' is not a flux unit" in capsys.readouterr().err
