"""The user-facing fast path (Magnifier), the fixed-shape ray evaluator and the compilation cache / counter."""
import dataclasses

import numpy as np
import pytest

from hilens_infer import random as hrandom
import hilens_infer
from hilens_infer import jaxcache
from hilens_infer.errors import InputError
from hilens_infer.lens.parametric import parse_lens_spec
from hilens_infer.raytrace import GridSettings, magnify_hi_disk
from hilens_infer.settings import jax_cache_dir
from hilens_infer.simulate import Magnifier, magnify_draws

SIS_SPEC = "sis:theta_e=20,ra=39.97134,dec=-1.58226,z=0.375"
# coarse but valid settings (0.4" pixels, r_d >= 0.5 pixel): the comparisons below are between two paths that
# use the same rays, so the accuracy of the settings does not enter
FAST = GridSettings(pixel_arcsec=0.4, search_half_size_arcsec=50, min_pixels_per_rd=0.5, max_pixel_arcsec=None)
CENTRE = (0.0, 30.0)  # 30" North of the SIS: one image, mu ~ 1.6


@pytest.fixture(scope="module")
def lens():
    return parse_lens_spec(SIS_SPEC)


def _draws(n, seed):
    rng = hrandom.rng(seed)
    return {"log_mhi": rng.uniform(8.5, 10.5, n), "r_c": np.exp(rng.normal(-0.1, 0.3, n)),
            "inc_deg": rng.uniform(0, 80, n), "pa_deg": rng.uniform(0, 180, n)}


def test_magnifier_is_magnify_draws_and_compiles_nothing_after_its_first_call(lens):
    """Magnifier's numbers are magnify_draws' with the declared mass range (same grids, same rays, same kernel:
    equal to float64 rounding of the block sums); after prepare() (every level's grid) a call with another draw
    count and new values builds no grid and compiles nothing (the fixed-shape kernels)."""
    m = Magnifier(lens, z=1.0, centre_arcsec=CENTRE, log_mhi_range=(8.5, 10.5), settings=FAST)
    d = _draws(37, 1)
    got = m.mu(d["log_mhi"], r_c=d["r_c"], inc_deg=d["inc_deg"], pa_deg=d["pa_deg"])
    ref = magnify_draws(lens, 1.0, CENTRE, d, FAST, log_mhi_range=(8.5, 10.5))["mu"]
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    m.prepare()
    n_grids = m.n_grids
    assert n_grids >= 2  # the thin disks (q down to 0.05) need finer pixels than the face-on ones
    d2 = _draws(53, 2)
    before = jaxcache.compile_stats()
    got2 = m.mu(d2["log_mhi"], r_c=d2["r_c"], inc_deg=d2["inc_deg"], pa_deg=d2["pa_deg"])
    one = m.mu(float(d2["log_mhi"][0]), r_c=float(d2["r_c"][0]), inc_deg=float(d2["inc_deg"][0]),
               pa_deg=float(d2["pa_deg"][0]))
    after = jaxcache.compile_stats()
    assert after["compiles"] == before["compiles"] and after["cache_hits"] == before["cache_hits"]
    assert m.n_grids == n_grids and got2.shape == (53,)
    assert isinstance(one, float) and one == pytest.approx(got2[0], rel=1e-12)  # a draw does not see the others


def test_magnifier_fixed_rc_and_agreement_with_one_disk(lens):
    """R_c can be fixed exactly (grids sized for that R_c: magnify_draws with rc_range=(R_c, R_c)); one disk agrees
    with magnify_hi_disk's own grid within the tracer's 0.2 % budget (different pixels: not the same rays)."""
    m = Magnifier(SIS_SPEC, z=1.0, centre_arcsec=CENTRE, log_mhi_range=(9.0, 10.0), r_c=2.0, settings=FAST)
    lm = np.array([9.2, 9.8])
    got = m.mu(lm, inc_deg=40.0, pa_deg=10.0)  # r_c defaults to the fixed value
    d = {"log_mhi": lm, "r_c": np.full(2, 2.0), "inc_deg": np.full(2, 40.0), "pa_deg": np.full(2, 10.0)}
    res = magnify_draws(lens, 1.0, CENTRE, d, FAST, log_mhi_range=(9.0, 10.0), rc_range=(2.0, 2.0))
    np.testing.assert_allclose(got, res["mu"], rtol=1e-12)
    single = magnify_hi_disk(lens, *CENTRE, 1.0, 9.8, 40.0, 10.0, r_c=2.0,
                             settings=GridSettings(pixel_arcsec=0.2, search_half_size_arcsec=80))
    assert got[1] == pytest.approx(single.mu, rel=2e-3)
    f = m.flux_jyhz(9.8, inc_deg=40.0, pa_deg=10.0)
    assert f == pytest.approx(single.flux_jyhz, rel=2e-3)


def test_magnifier_names_bad_input(lens):
    m = Magnifier(lens, z=1.0, centre_arcsec=CENTRE, settings=FAST)
    with pytest.raises(InputError, match="inc_deg is required"):
        m.mu(9.0, pa_deg=0.0)
    with pytest.raises(InputError, match=r"inc_deg\[1\] = 95"):
        m.mu([9.0, 9.0], inc_deg=[10.0, 95.0], pa_deg=0.0)
    with pytest.raises(InputError, match="r_c must be"):
        Magnifier(lens, z=1.0, centre_arcsec=CENTRE, r_c=0.0)
    with pytest.raises(InputError, match="log_mhi_range"):
        Magnifier(lens, z=1.0, centre_arcsec=CENTRE, log_mhi_range=(11, 8))
    with pytest.raises(InputError, match="position"):
        Magnifier(lens, z=1.0)
    assert hilens_infer.Magnifier is Magnifier  # re-exported at the top of the package


def test_ray_table_over_several_chunks_equals_the_grid_sum(lens, monkeypatch):
    """A table cut into several device chunks (chunk size lowered to 8192 rays) sums, per draw, exactly the rays of
    its prefix (float64 equal to a direct sum over the prefix to 1e-12, and to SourcePlaneGrid.magnification's sum
    over every ray within the tail truncation),
    float32 equals float64 to 1e-6 (measured ~1e-8); the largest disk uses every ray (rounding only)."""
    from hilens_infer.raytrace import HI_DISK, RayTable, build_source_plane_grid, hi_disk_params, raytable

    monkeypatch.setattr(raytable, "_CHUNK", 8192)  # one step of the evaluator
    d = _draws(6, 3)
    p = hi_disk_params(d["log_mhi"], d["r_c"], d["inc_deg"], d["pa_deg"], *CENTRE, 1.0)
    rd = p["r_d_arcsec"]
    from hilens_infer.raytrace import hi_disk_radius_arcsec

    st = dataclasses.replace(FAST, pixel_arcsec=0.2, search_half_size_arcsec=80.0)
    g = build_source_plane_grid(lens, 1.0, CENTRE, hi_disk_radius_arcsec(rd.max()), st)
    t = g.to_ray_table()
    assert t.n_chunks >= 3
    ref = np.array([float(g.magnification(HI_DISK, {k: v[i] for k, v in p.items()})) for i in range(rd.size)])
    got64 = t.magnifications(p, precision="float64")
    got32 = t.magnifications(p)
    # exactly the sum over each draw's prefix of the sorted table, whatever the chunk boundaries
    from hilens_infer.hi.disk import projected_surface_density

    dx, dy, w = t._host64
    cx, cy = t.centre_arcsec
    k = t.rays_summed(rd)
    direct = [float(np.sum(w[:n] * np.asarray(projected_surface_density(
        dx[:n], dy[:n], p["x0"][i] - cx, p["y0"][i] - cy, rd[i], p["r_c"][i], p["mass"][i], p["inc_rad"][i],
        p["pa_rad"][i]))) / p["mass"][i]) for i, n in enumerate(k)]
    np.testing.assert_allclose(got64, direct, rtol=1e-12)
    # the prefix leaves out < tail_fraction x 2 pi / N(R_c) of the mass (raytrace.hidisk): < 1.7e-4 for R_c <= 10
    np.testing.assert_allclose(got64, ref, rtol=2e-4)
    np.testing.assert_allclose(got32, got64, rtol=1e-6)
    big = int(np.argmax(rd))
    assert got64[big] == pytest.approx(ref[big], rel=1e-9)
    lean = g.to_ray_table(keep_float64=False)  # the simulations' table: the same float32 numbers
    np.testing.assert_array_equal(lean.magnifications(p), got32)
    with pytest.raises(InputError, match="keep_float64"):
        lean.magnifications(p, precision="float64")


def test_persistent_cache_switch_and_unwritable_folder(tmp_path, monkeypatch):
    """HILENS_JAX_CACHE=0 turns the cache off; a folder that cannot be created only warns (never raises)."""
    monkeypatch.setenv("HILENS_JAX_CACHE", "0")
    assert jaxcache.enable_persistent_cache() is None
    assert jaxcache.persistent_cache_status()["reason"] == "HILENS_JAX_CACHE is off"
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.warns(RuntimeWarning, match="cannot be written"):
        assert jaxcache.enable_persistent_cache(blocker / "jax") is None
    monkeypatch.setenv("HILENS_JAX_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert jax_cache_dir() == tmp_path / "elsewhere"
    monkeypatch.delenv("HILENS_JAX_CACHE_DIR")
    monkeypatch.setenv("HILENS_CACHE", str(tmp_path / "root"))
    assert jax_cache_dir() == tmp_path / "root" / "jax"
