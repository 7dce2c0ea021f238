"""Tests of hilens_infer.hi.kinematics: BTFR flat speed, rotation curves, dispersion default, Doppler conventions."""
import math

import hilens_infer  # noqa: F401  (x64 before any array is built)

import jax
import numpy as np
import pytest

from hilens_infer.constants import C_KMS, NU_HI_MHZ
from hilens_infer.errors import InputError
from hilens_infer.hi.kinematics import (HELIUM_FACTOR, LELLI2019, SIGMA_HI_KMS, BaryonicTullyFisher, DiskKinematics,
                                        arctan_curve, disk_kinematics, doppler_factor, log_baryonic_mass,
                                        observed_frequency_mhz, optical_velocity_kms, polyex_curve,
                                        radio_velocity_kms, source_velocity_kms, vflat_kms)


@pytest.mark.parametrize("log_mstar, log_mhi", [(9.0, 9.5), (10.5, 9.8), (8.0, 9.0)])
def test_baryonic_mass_and_btfr_round_trip(log_mstar, log_mhi):
    mb = 10**log_mstar + HELIUM_FACTOR * 10**log_mhi
    assert float(log_baryonic_mass(log_mstar, log_mhi)) == pytest.approx(math.log10(mb), abs=1e-13)
    v = float(vflat_kms(log_mstar, log_mhi))
    # the relation as published: log M_b = s log V_f + I
    assert LELLI2019.slope * math.log10(v) + LELLI2019.intercept == pytest.approx(math.log10(mb), abs=1e-12)
    # an offset in dex is an offset of log V
    assert float(vflat_kms(log_mstar, log_mhi, 0.05)) == pytest.approx(v * 10**0.05, rel=1e-13)


def test_velocity_scatter_is_the_orthogonal_scatter_projected():
    rel = LELLI2019
    # a point displaced along log V by the stated scatter lies sigma_perp from the line (orthogonal distance)
    x0 = 2.2
    y0 = rel.slope * x0 + rel.intercept
    d = abs(y0 - rel.slope * (x0 + rel.log_v_scatter_dex) - rel.intercept) / math.sqrt(1 + rel.slope**2)
    assert d == pytest.approx(rel.sigma_perp_dex, rel=1e-12)
    # the abstract's "~6 per cent" orthogonal scatter
    assert 10**rel.sigma_perp_dex - 1 == pytest.approx(0.06, abs=0.005)
    assert rel.describe()["verified"] is False


def test_rotation_curves():
    r = np.array([0.0, 1.0, 3.0, 1e6])
    v = np.asarray(arctan_curve(r, 200.0, 3.0))
    assert v[0] == 0.0 and v[2] == pytest.approx(100.0, rel=1e-14) and v[3] == pytest.approx(200.0, rel=1e-5)
    vp = np.asarray(polyex_curve(r, 150.0, 1.0, 0.0))
    assert vp[1] == pytest.approx(150.0 * (1 - math.exp(-1)), rel=1e-14) and vp[3] == pytest.approx(150.0)
    assert float(polyex_curve(2.0, 150.0, 1.0, 0.1)) == pytest.approx(150.0 * (1 - math.exp(-2)) * 1.2, rel=1e-14)
    kin = DiskKinematics(v_flat_kms=200.0, r_turn_kpc=3.0)
    assert kin.sigma_kms == SIGMA_HI_KMS
    np.testing.assert_allclose(np.asarray(kin.rotation_speed(r)), v, rtol=1e-15)
    # jit and grad go through
    g = jax.grad(lambda rr: arctan_curve(rr, 200.0, 3.0))(3.0)
    assert float(g) == pytest.approx(2 / math.pi * 200.0 / 3.0 / 2.0, rel=1e-12)


def test_disk_kinematics_from_masses():
    kin = disk_kinematics(9.5, 10.0, 5.0, x_turn=0.5)
    assert kin.r_turn_kpc == pytest.approx(2.5)
    assert kin.v_flat_kms == pytest.approx(float(vflat_kms(10.0, 9.5)))
    other = disk_kinematics(9.5, 10.0, 5.0, relation=BaryonicTullyFisher(slope=4.0, intercept=1.7))
    assert other.v_flat_kms == pytest.approx(10 ** ((float(log_baryonic_mass(10.0, 9.5)) - 1.7) / 4.0))
    with pytest.raises(InputError, match="x_turn"):
        disk_kinematics(9.5, 10.0, 5.0, x_turn=0.0)
    with pytest.raises(InputError, match="curve"):
        DiskKinematics(v_flat_kms=100.0, r_turn_kpc=1.0, curve="flat")
    with pytest.raises(InputError, match="sigma_kms"):
        DiskKinematics(v_flat_kms=100.0, r_turn_kpc=1.0, sigma_kms=-1.0)


def test_frequency_and_velocity_conventions():
    z = 0.725
    nu_sys = NU_HI_MHZ / (1 + z)
    assert float(observed_frequency_mhz(0.0, z)) == pytest.approx(nu_sys, rel=1e-15)
    u = np.array([-400.0, -10.0, 0.0, 55.0, 300.0])
    nu = np.asarray(observed_frequency_mhz(u, z))
    np.testing.assert_allclose(source_velocity_kms(nu, z), u, atol=1e-9)
    # first order: the optical velocity of u is c z + u (1 + z)
    np.testing.assert_allclose(optical_velocity_kms(nu), C_KMS * z + u * (1 + z), rtol=0, atol=1.0)
    assert optical_velocity_kms(nu_sys) == pytest.approx(C_KMS * z, rel=1e-13)
    assert radio_velocity_kms(nu_sys) == pytest.approx(C_KMS * z / (1 + z), rel=1e-13)
    assert float(doppler_factor(0.0)) == 1.0
