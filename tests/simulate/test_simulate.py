"""Priors, seeded draws, chunking, SimulationSet chunks on disk (atomic, resumable), summaries and figures."""
import json
import math

import numpy as np
import pytest
import xarray as xr
from scipy import stats

from hilens_infer import random as hrandom
from hilens_infer import simulate as S
from hilens_infer.simulate import grids as S_grids
from hilens_infer.simulate import lenses as S_lenses
from hilens_infer.cosmology import PLANCK15
from hilens_infer.errors import InputError
from hilens_infer.hi.disk import solve_rd_kpc
from hilens_infer.hi.scaling import MADDOX2015
from hilens_infer.lens.parametric import parse_lens_spec
from hilens_infer.raytrace import GridSettings
from hilens_infer.simset import synthetic_simset, validate_simset
from hilens_infer.sources import Source

SIS_SPEC = "sis:theta_e=20,ra=39.97134,dec=-1.58226,z=0.375"
FAST = GridSettings(pixel_arcsec=0.4, search_half_size_arcsec=50, min_pixels_per_rd=0.5)
# a source 30" North of an SIS (theta_E = 20" for D_LS/D_S = 1): one image, point mu = 1 + eff theta_E / beta
SRC = Source(name="north30", z=1.0, ra_deg=39.97134, dec_deg=-1.58226 + 30 / 3600)
FIXED = Source(name="fixed", z=1.0, ra_deg=39.97134, dec_deg=-1.58226 + 30 / 3600, inc_deg=80.0, inc_sigma_deg=15.0,
               pa_deg=175.0, pa_sigma_deg=10.0)


def cfg(**kw):
    base = dict(n=12, chunk=6, prior="uniform:8,9", settings=FAST)
    base.update(kw)
    return S.SimulationConfig(**base)


# --------------------------------------------------------------------------------------------- priors
def test_mass_prior_specs_and_errors():
    assert S.MassPrior.parse("uniform:8,11").attr() == "uniform:8,11"
    assert S.MassPrior.parse("normal:9.84,0.27").attr() == "normal:9.84,0.27"
    with pytest.raises(InputError, match="range .* is empty"):
        S.MassPrior.parse("uniform:9,9")
    with pytest.raises(InputError, match="range .* is empty"):
        S.MassPrior.parse("uniform:10,8")
    with pytest.raises(InputError, match="sd must be > 0"):
        S.MassPrior.parse("normal:9,0")
    with pytest.raises(InputError, match="expected uniform:LO,HI"):
        S.MassPrior.parse("flat:8,9")
    with pytest.raises(InputError, match="not known"):
        S.MassPrior.parse("mstar", SRC)
    src = SRC.with_stellar_mass(10.5, 0.1, 10.0, 2.0)
    p = S.MassPrior.parse("mstar", src)
    m, sd = src.intrinsic_log_mstar()
    assert p.kind == "mstar" and (p.a, p.b) == pytest.approx((m, sd))
    d = p.describe()
    assert d["mhi_relation"] == MADDOX2015.describe()  # the relation travels with every prior


def test_draw_distributions_follow_method_priors():
    n = 20000
    d = S.draw_parameters(hrandom.key(1), n, S.MassPrior.parse("uniform:8,11"))
    assert stats.kstest((d["log_mhi"] - 8) / 3, "uniform").pvalue > 1e-3
    assert stats.kstest(d["pa_deg"] / 180.0, "uniform").pvalue > 1e-3 and d["pa_deg"].max() < 180
    assert stats.kstest(np.cos(np.radians(d["inc_deg"])), "uniform").pvalue > 1e-3  # density sin(i)
    lr = np.log(d["r_c"])
    assert abs(lr.mean() + 0.1) < 0.01 and abs(lr.std() - 0.3) < 0.01
    f = S.draw_parameters(hrandom.key(2), n, S.MassPrior.parse("uniform:8,11"), FIXED)
    assert f["inc_deg"].min() >= 0 and f["inc_deg"].max() <= 90  # folded back at 90
    assert f["pa_deg"].min() >= 0 and f["pa_deg"].max() < 180  # wrapped mod 180
    # PA ~ Normal(175, 10) wrapped: circular mean (period 180) is 175
    ang = np.angle(np.mean(np.exp(2j * np.radians(f["pa_deg"]))), deg=True) / 2 % 180
    assert ang == pytest.approx(175.0, abs=0.5)
    # reflection of Normal(80, 15) at 90: the folded density equals the sum of the two branches
    h, e = np.histogram(f["inc_deg"], bins=9, range=(0, 90), density=True)
    c = 0.5 * (e[1:] + e[:-1])
    pdf = stats.norm.pdf(c, 80, 15) + stats.norm.pdf(180 - c, 80, 15) + stats.norm.pdf(-c, 80, 15)
    assert np.allclose(h[-3:], pdf[-3:], rtol=0.1)


def test_mstar_prior_propagates_hierarchically():
    src = SRC.with_stellar_mass(10.0, 0.2, 4.0, 0.0)
    p = S.MassPrior.parse("mstar", src)
    d = p.sample(hrandom.key(3), 40000)
    m_int = 10.0 - math.log10(4.0)
    assert d["log_mstar"].mean() == pytest.approx(m_int, abs=0.01)
    mean, sc = (np.asarray(v) for v in MADDOX2015(d["log_mstar"]))
    z = (d["log_mhi"] - mean) / sc
    assert abs(z.mean()) < 0.02 and abs(z.std() - 1) < 0.02
    mu, sd = p.log_mhi_moments()
    assert d["log_mhi"].mean() == pytest.approx(mu, abs=0.02)
    assert d["log_mhi"].std() == pytest.approx(sd, rel=0.05)


def test_chunk_plan_and_realisation_indices():
    plan = S.chunk_plan(10, 4)
    assert [c.size for c in plan] == [4, 4, 2] and [c.start for c in plan] == [0, 4, 8]
    plan = S.chunk_plan(11, 4, [3, 8])
    assert [(c.realisation, c.size) for c in plan] == [(3, 4), (3, 2), (8, 4), (8, 1)]
    assert [c.index for c in plan] == [0, 1, 2, 3] and sum(c.size for c in plan) == 11
    assert S.realisation_indices(100, 4) == [12, 37, 62, 87]
    with pytest.raises(InputError, match="only 2 MCMC samples"):
        S.realisation_indices(2, 3)


# --------------------------------------------------------------------------------------------- physics
def test_small_disks_have_the_point_magnification():
    lens = parse_lens_spec(SIS_SPEC)
    eff = float(PLANCK15.lens_efficiency(0.375, 1.0))
    # supersample 2: with one ray per pixel a nearly edge-on disk (q = cos i ~ 0.06) whose major axis
    # runs along a lattice axis is aliased (seen: +7 % at i = 86.7 deg, PA = 91.5 deg, pixel = r_d / 2)
    ds = S.simulate(SRC, SIS_SPEC, cfg(n=6, chunk=6, prior="uniform:7,7.5",
                                       settings=GridSettings(pixel_arcsec=0.1, supersample=2,
                                                             search_half_size_arcsec=50)))
    mu_point = 1 + eff * 20.0 / 30.0  # SIS, beta = 30" (no second image: beta > theta_E)
    assert np.allclose(ds["mu"].values, mu_point, rtol=2e-3)
    assert lens.z_lens == 0.375


def test_simulation_set_contents_and_provenance():
    ds = S.simulate(FIXED, SIS_SPEC, cfg())
    validate_simset(ds)
    assert ds.sizes["draw"] == 12 and list(ds["draw"].values) == list(range(12))
    a = ds.attrs
    for k in ("source", "z_source", "lens_model", "prior", "seed", "hilens_version", "mhi_relation", "prior_json",
              "grid_settings", "grids_json", "source_json", "lens_spec", "config_hash", "key_derivation"):
        assert k in a
    assert json.loads(a["mhi_relation"]) == MADDOX2015.describe()
    assert a["prior"] == "uniform:8,9" and a["lens_spec"] == SIS_SPEC
    flux = PLANCK15.hi_flux_jyhz(ds["log_mhi"].values, ds["mu"].values, 1.0)
    assert np.allclose(ds["flux_jyhz"].values, flux, rtol=1e-12)
    rd = np.asarray(solve_rd_kpc(ds["log_mhi"].values, ds["r_c"].values))
    assert np.allclose(ds["r_d_kpc"].values, rd, rtol=1e-9)
    grids = json.loads(a["grids_json"])
    # one grid per pixel level the first chunk's draws need (chunk = 6; the attributes are the first chunk's):
    # level k has pixel 0.4" / 2^k (FAST) and holds exactly the draws whose scale length and thickness need it
    last = ds.isel(draw=slice(0, 6))
    kpa = float(PLANCK15.kpc_per_arcsec(1.0))
    lv = FAST.pixel_levels(last["r_d_kpc"].values / kpa, np.cos(np.radians(last["inc_deg"].values)))
    assert sorted(g["level"] for g in grids) == sorted(set(lv.tolist()))
    assert {g["level"]: g["n_draws"] for g in grids} == {int(k): int((lv == k).sum()) for k in set(lv.tolist())}
    assert all(g["pixel_arcsec"] == pytest.approx(0.4 / 2 ** g["level"]) for g in grids)
    assert "Normal(80" in json.loads(a["nuisance_json"])["inc_deg"]


def test_reproducible_and_independent_of_chunk_history():
    c = cfg(n=12, chunk=4, seed=7)
    full = S.simulate(SRC, SIS_SPEC, c)
    again = S.simulate(SRC, SIS_SPEC, c)
    xr.testing.assert_identical(full, again)
    # chunk 2 alone, in a fresh process state (no cached grids), equals chunk 2 of the full run
    S_grids._GRID_CACHE.clear()
    plan = S.chunk_plan(c.n, c.chunk)
    lens = S.load_lens_cached(SIS_SPEC)
    one = S.simulate_chunk(SRC, lens, c, plan[2], lens_spec=SIS_SPEC)
    for v in ("log_mhi", "r_c", "inc_deg", "pa_deg", "mu", "flux_jyhz"):
        assert np.array_equal(one[v].values, full[v].values[8:12])
    # the draws of chunk k come from the generator of (seed, k)
    d = S.draw_parameters(S.chunk_rng(7, 2), 4, c.mass_prior(SRC))
    assert np.array_equal(d["pa_deg"], one["pa_deg"].values)
    other = S.simulate(SRC, SIS_SPEC, cfg(n=12, chunk=4, seed=8))
    assert not np.array_equal(other["pa_deg"].values, full["pa_deg"].values)


class _FakeMCMC:
    """A lens 'model' with MCMC realisations: realisation k is an SIS with theta_E = 18 + k."""

    n_realisations = 5

    def __init__(self):
        self._base = parse_lens_spec(SIS_SPEC)
        self.name, self.z_lens, self.frame = "fake-mcmc", 0.375, self._base.frame

    def source_positions(self, x, y, z, cosmology=None):
        return self._base.source_positions(x, y, z, cosmology)

    def footprint(self):
        return None

    def realisation(self, k):
        return parse_lens_spec(f"sis:theta_e={18 + k},ra=39.97134,dec=-1.58226,z=0.375")


def test_realisations_are_recorded_per_draw(monkeypatch):
    spec = "fake-mcmc.par"
    monkeypatch.setitem(S_lenses._LENS_CACHE, (spec, None, None), _FakeMCMC())
    ds = S.simulate(SRC, spec, cfg(n=8, chunk=4, realisations=2, prior="uniform:7,7.5",
                                   settings=GridSettings(pixel_arcsec=0.2, supersample=2,
                                                                 search_half_size_arcsec=50)))
    real = ds["realisation"].values
    assert list(real) == [1] * 4 + [3] * 4  # rows floor((j + 1/2) 5 / 2) = 1, 3
    eff = float(PLANCK15.lens_efficiency(0.375, 1.0))
    mu = ds["mu"].values
    assert np.allclose(mu[:4], 1 + eff * 19 / 30, rtol=5e-3) and np.allclose(mu[4:], 1 + eff * 21 / 30, rtol=5e-3)
    with pytest.raises(InputError, match="no MCMC samples"):
        S.simulate(SRC, SIS_SPEC, cfg(realisations=2))


def test_bad_inputs_are_named_errors():
    from hilens_infer.errors import FootprintError
    from hilens_infer.lens.parametric import ParametricLens

    base = parse_lens_spec(SIS_SPEC)
    boxed = ParametricLens(base.name, base.frame, base.z_lens, base.components, footprint=(-20, 20, -20, 20))
    with pytest.raises(FootprintError, match="north30.*outside the footprint"):
        S.simulate(SRC, None, cfg(), lens=boxed)
    with pytest.raises(InputError, match="larger than the lens redshift"):
        S.simulate(Source(name="fg", z=0.3, ra_deg=39.97, dec_deg=-1.58), SIS_SPEC, cfg())
    with pytest.raises(InputError, match="empty"):
        S.simulate(SRC, SIS_SPEC, cfg(prior="uniform:9,8"))
    with pytest.raises(InputError, match="n must be a positive integer"):
        cfg(n=0)


# --------------------------------------------------------------------------------------------- files
def test_chunks_on_disk_resume_and_conflicts(tmp_path):
    c = cfg(n=12, chunk=4, seed=3)
    res = S.simulate_to_dir(SRC, SIS_SPEC, c, tmp_path)
    assert res.computed == [0, 1, 2] and all(p.is_file() for p in res.paths)
    assert not list(tmp_path.glob(".*"))  # no temporary files left
    ref = S.open_ensemble(res.paths)
    assert list(ref["draw"].values) == list(range(12))
    xr.testing.assert_allclose(ref[["mu", "log_mhi"]], S.simulate(SRC, SIS_SPEC, c)[["mu", "log_mhi"]], rtol=0)
    with pytest.raises(InputError, match="--resume"):
        S.simulate_to_dir(SRC, SIS_SPEC, c, tmp_path)
    again = S.simulate_to_dir(SRC, SIS_SPEC, c, tmp_path, resume=True)
    assert again.computed == [] and again.skipped == [0, 1, 2]
    # a lost chunk and a truncated one are redone, bit for bit
    before = [xr.load_dataset(p) for p in res.paths]
    res.paths[1].unlink()
    res.paths[2].write_bytes(res.paths[2].read_bytes()[:100])
    redo = S.simulate_to_dir(SRC, SIS_SPEC, c, tmp_path, resume=True)
    assert redo.computed == [1, 2] and redo.skipped == [0]
    for b, p in zip(before, res.paths):
        xr.testing.assert_identical(b, xr.load_dataset(p))
    # a different configuration in the same folder is refused, not overwritten
    with pytest.raises(InputError, match="different configuration"):
        S.simulate_to_dir(SRC, SIS_SPEC, cfg(n=12, chunk=4, seed=4), tmp_path, resume=True)


def test_open_ensemble_refuses_overlapping_chunks(tmp_path):
    res = S.simulate_to_dir(SRC, SIS_SPEC, cfg(n=8, chunk=4), tmp_path)
    dup = tmp_path / "copy"
    dup.mkdir()
    from hilens_infer.errors import FileFormatError

    with pytest.raises(FileFormatError, match="overlap"):
        S.open_ensemble([res.paths[0], res.paths[0]])
    groups = S.find_chunks(tmp_path)
    assert list(groups.values()) == [res.paths]


# --------------------------------------------------------------------------------------------- summaries
def test_summaries_on_a_known_ensemble():
    ds = synthetic_simset(hrandom.key(0), 4000, (8.0, 11.0))
    b = S.mu_mhi_bands(ds, edges=np.array([8.0, 9.0, 10.0, 11.0]))
    x, mu = ds["log_mhi"].values, ds["mu"].values
    sel = (x >= 9) & (x < 10)
    assert b["n"][1] == sel.sum()
    assert b["mean"][1] == pytest.approx(mu[sel].mean())
    assert (b["lo68"][1], b["hi68"][1]) == pytest.approx(tuple(np.percentile(mu[sel], [16, 84])))
    assert np.all(b["lo95"] <= b["lo68"]) and np.all(b["hi68"] <= b["hi95"])
    fd = S.flux_distribution(ds)
    assert fd["cdf"][-1] == 1.0 and np.all(np.diff(fd["flux"]) >= 0)
    assert np.mean(ds["flux_jyhz"].values <= fd["hi68"]) == pytest.approx(0.84, abs=0.01)
    c = S.correlation_mu_mhi(ds)
    assert c["r_log"] == pytest.approx(np.corrcoef(mu, x)[0, 1])
    assert c["r_log"] < 0  # the synthetic model's mean log mu falls with mass
    row = S.summarize_simset(ds)
    assert row["n"] == 4000 and row["corr_mu_logmhi"] == pytest.approx(c["r_log"])


def test_images_maps_and_pa_sensitivity(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from hilens_infer import plots

    lens = parse_lens_spec(SIS_SPEC)
    fine = GridSettings(pixel_arcsec=0.2, supersample=2, search_half_size_arcsec=50)
    ds = S.simulate(FIXED, SIS_SPEC, cfg(n=6, chunk=6, prior="uniform:8,8.5", settings=fine))
    mean = S.mean_lensed_image(ds, lens, n_max=6, settings=fine)
    flux = mean["image"].sum() * mean["pixel_arcsec"] ** 2  # the image's total is the mean lensed flux
    assert flux == pytest.approx(ds["flux_jyhz"].values.mean(), rel=3e-3)
    p = S.write_mean_image(tmp_path / "m.fits", mean["image"], mean["wcs"], ds, 6)
    from astropy.io import fits

    assert fits.getheader(p)["BUNIT"].startswith("Jy Hz")
    prod = S.source_plane_products(ds, mean["grid"], n_max=6)
    assert prod["mu_map"].ndim == 2 and prod["disk"].max() > 0
    pa = S.mu_versus_pa(FIXED, lens, 8.5, pa_deg=np.arange(0, 180, 30.0), settings=FAST)
    assert pa["mu"].shape == (6,) and pa["inc_deg"] == 80.0
    face_on = S.mu_versus_pa(FIXED, lens, 8.5, pa_deg=np.arange(0, 180, 30.0), inc_deg=0.0, settings=FAST)
    assert np.ptp(face_on["mu"]) < 1e-6 * face_on["mu"].mean()  # a face-on disk has no PA (float32 rays: ~1e-7)
    for fig in (plots.plot_mu_mhi(S.mu_mhi_bands(ds)), plots.plot_flux_cdf(S.flux_distribution(ds)),
                plots.plot_mean_image_field(mean, lens, 1.0, critical_pixel=2.0),
                plots.plot_source_plane_map(prod), plots.plot_mu_vs_pa(pa, {"adopted": 175.0})):
        fig.savefig(tmp_path / "f.png")
        matplotlib.pyplot.close(fig)
    _, ax = matplotlib.pyplot.subplots()  # the figure contract: drawn into the given axes, that figure returned
    assert plots.plot_mu_vs_pa(pa, ax=ax) is ax.figure
    matplotlib.pyplot.close(ax.figure)


# --------------------------------------------------------------------------------------------- CLI
def test_cli_simulate_and_summarize(tmp_path, capsys):
    from hilens_infer.cli import main
    from hilens_infer.sources import write_source

    src = write_source(FIXED, tmp_path / "fixed.toml")
    out = tmp_path / "out"
    rc = main(["simulate", str(src), "--lens", SIS_SPEC, "--n", "8", "--chunk", "4", "--prior", "uniform:8,8.5",
               "--out", str(out), "--pixel", "0.4", "--seed", "2", "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "2 chunk(s) computed" in text and "corr(mu_HI, M_HI)" in text
    assert len(list(out.glob("fixed__*.nc"))) == 2
    rc = main(["simulate", str(src), "--lens", SIS_SPEC, "--n", "8", "--chunk", "4", "--prior", "uniform:8,8.5",
               "--out", str(out), "--pixel", "0.4", "--seed", "2", "--no-progress", "--resume"])
    assert rc == 0 and "0 chunk(s) computed, 2 skipped" in capsys.readouterr().out
    assert main(["simulate", str(src), "--lens", SIS_SPEC, "--prior", "uniform:9,8", "--out", str(out)]) == 2
    assert "empty" in capsys.readouterr().err
    # the M*-based prior with the stellar mass given on the command line (the file has none)
    out2 = tmp_path / "out2"
    rc = main(["simulate", str(src), "--lens", SIS_SPEC, "--n", "4", "--chunk", "4", "--prior", "mstar",
               "--log-mstar", "10.5,0.1", "--mu-image", "5,1", "--out", str(out2), "--pixel", "0.4", "--no-progress"])
    assert rc == 0
    ds = S.open_ensemble(sorted(out2.glob("*.nc")))
    m = 10.5 - math.log10(5)
    assert ds.attrs["prior"].startswith(f"mstar:{m:.6f}"[:10]) and "log_mstar" in ds
    assert json.loads(ds.attrs["prior_json"])["mhi_relation"]["relation"].startswith("Maddox2015")
    capsys.readouterr()
    assert main(["summarize", str(out), "--no-images"]) == 0
    summ = out / "summary"
    assert (summ / "summary.csv").is_file() and len(list(summ.glob("*_mu_mhi.png"))) == 1
    rows = json.loads((summ / "summary.json").read_text())
    assert rows[0]["n"] == 8 and "Maddox" in rows[0]["mhi_relation"]


def test_ray_table_equals_the_grid_sum_and_prefix_is_exact_to_the_tail():
    """The flat, distance-sorted ray table gives SourcePlaneGrid.magnification's numbers; evaluating only the
    rays within each draw's tail radius changes mu by less than the tail fraction (1e-5); float32 rays agree."""
    from hilens_infer.raytrace import HI_DISK, RayTable, hi_disk_params

    lens = parse_lens_spec(SIS_SPEC)
    st = GridSettings(pixel_arcsec=0.2, search_half_size_arcsec=50)
    centre = (0.0, 0.5)  # on the caustic: an Einstein ring, refined pixels on the critical curve
    d = S.draw_parameters(hrandom.key(4), 8, S.MassPrior.parse("uniform:8,9"))
    p = hi_disk_params(d["log_mhi"], d["r_c"], d["inc_deg"], d["pa_deg"], *centre, 1.0, PLANCK15)
    p = {k: np.asarray(v) for k, v in p.items()}
    rd = p["r_d_arcsec"]
    from hilens_infer.raytrace import build_source_plane_grid, hi_disk_radius_arcsec

    g = build_source_plane_grid(lens, 1.0, centre, hi_disk_radius_arcsec(rd.max()), st.for_disk(rd.min()), PLANCK15)
    table = g.to_ray_table()
    assert g.ref_rows.size > 0
    ref = np.array([float(g.magnification(HI_DISK, {k: v[i] for k, v in p.items()})) for i in range(rd.size)])
    got64 = table.magnifications(p, precision="float64")
    got = table.magnifications(p)  # float32 rays, float64 block sums
    np.testing.assert_allclose(got64, ref, rtol=2e-5)  # truncation at each draw's tail radius: < ~1e-5 of the mass
    np.testing.assert_allclose(got, got64, rtol=1e-6)  # float32: measured ~1e-8
    big = np.argmax(rd)  # the largest disk uses (nearly) every ray: agreement to rounding
    assert got64[big] == pytest.approx(ref[big], rel=1e-6)


@pytest.mark.slow
@pytest.mark.data
def test_lenstool_realisations_behind_abell370(shared_data):
    """--realisations on the CATS model: one realisation per chunk, recorded per draw, different lenses."""
    spec = str(shared_data / "hff_lenstool/abell370/cats_v4/best.par")
    from hilens_infer.sources import load_source

    arc = load_source("a370-great-arc")
    ds = S.simulate(arc, spec, cfg(n=4, chunk=2, realisations=2, prior="uniform:8,8.2",
                                   settings=GridSettings(pixel_arcsec=0.2, min_pixels_per_rd=0.5)))
    assert list(ds["realisation"].values) == [0, 0, 1, 1]  # bayes.dat has 2 rows: both used
    assert ds.attrs["lens_model"] == "abell370/cats_v4/best.par"
    lens0 = S.load_lens_cached(spec, None, 0)
    lens1 = S.load_lens_cached(spec, None, 1)
    assert arc.source_offsets(lens0) != arc.source_offsets(lens1)  # each realisation re-traces the images
    validate_simset(ds)
