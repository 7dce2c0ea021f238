"""Cosmology: distances against astropy and textbook identities, the HI flux-mass relation."""
import numpy as np
import pytest
from astropy import cosmology as ac
from astropy import units as u

from hilens_infer.constants import HI_MASS_CONST
from hilens_infer.cosmology import PLANCK15, Cosmology


def test_default_is_planck15():
    c = PLANCK15.astropy_cosmology
    assert c.H0.value == pytest.approx(67.74)
    assert c.Om0 == pytest.approx(0.3075)


def test_etherington_reciprocity():
    # D_L = (1+z)^2 D_A (Etherington 1933) holds for any metric theory
    z = np.array([0.1, 0.725, 1.43, 3.0])
    assert np.allclose(PLANCK15.luminosity_distance_mpc(z), (1 + z) ** 2 * PLANCK15.angular_diameter_distance_mpc(z),
                       rtol=1e-12)


def test_lens_efficiency_values_and_zero_in_front():
    e = PLANCK15.lens_efficiency(0.375, 0.725)
    dls = PLANCK15.angular_diameter_distance_z1z2_mpc(0.375, 0.725)
    ds = ac.Planck15.angular_diameter_distance(0.725).to_value(u.Mpc)
    assert e == pytest.approx(dls / ds, rel=1e-12)
    assert PLANCK15.lens_efficiency(0.375, 0.3) == 0.0
    # efficiency rises monotonically behind the lens and stays below 1
    zs = np.linspace(0.4, 10, 50)
    ee = PLANCK15.lens_efficiency(0.375, zs)
    assert np.all(np.diff(ee) > 0) and np.all(ee < 1)


@pytest.mark.parametrize("cosmo", [PLANCK15, Cosmology.from_params(70, 0.3, 0.7),
                                   Cosmology.from_params(50, 1.0, 0.0), Cosmology.from_params(70, 0.3, 0.6)])
def test_jax_table_matches_astropy(cosmo):
    t = cosmo.table()
    z = np.array([0.05, 0.308, 0.725, 1.05, 2.0, 6.0, 9.0])
    da = np.asarray(t.angular_diameter_distance_mpc(z))
    assert np.allclose(da, cosmo.angular_diameter_distance_mpc(z), rtol=2e-6)
    eff = np.asarray(t.lens_efficiency(0.375, z))
    ref = cosmo.lens_efficiency(0.375, z)
    assert np.allclose(eff, ref, rtol=5e-6, atol=1e-9)
    assert np.allclose(np.asarray(t.luminosity_distance_mpc(z)), cosmo.luminosity_distance_mpc(z), rtol=2e-6)


def test_flux_mass_relation_and_inverse():
    z = 0.725
    dl = PLANCK15.luminosity_distance_mpc(z)
    # S = mu M / (49.7 D_L^2): a 10^10 Msun disk magnified 10 times
    s = PLANCK15.hi_flux_jyhz(10.0, 10.0, z)
    assert s == pytest.approx(10 * 1e10 / (HI_MASS_CONST * dl**2), rel=1e-12)
    assert PLANCK15.hi_log_mass(s, 10.0, z) == pytest.approx(10.0, abs=1e-12)
    with pytest.raises(ValueError):
        PLANCK15.hi_log_mass(-1.0, 10.0, z)


def test_arcsec_kpc_round_trip():
    z = np.array([0.3, 0.725, 1.428])
    kpc = PLANCK15.arcsec_to_kpc(2.0, z)
    assert np.allclose(PLANCK15.kpc_to_arcsec(kpc, z), 2.0)
    # Planck15 at z = 0.725: 7.455 kpc/arcsec (astropy kpc_proper_per_arcmin / 60)
    ref = ac.Planck15.kpc_proper_per_arcmin(0.725).to_value(u.kpc / u.arcmin) / 60
    assert PLANCK15.kpc_per_arcsec(0.725) == pytest.approx(ref, rel=1e-10)


def test_bad_redshift_rejected():
    with pytest.raises(ValueError, match="z"):
        PLANCK15.angular_diameter_distance_mpc(-0.1)
    with pytest.raises(ValueError):
        PLANCK15.luminosity_distance_mpc(np.nan)
