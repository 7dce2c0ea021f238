"""Tabulated deflection of slow lens models (hilens_infer.lens.tabulated) and its use by simulations.

The fast tests use a two-plane analytic lens (a cored SIE + shear cluster at z = 0.375 and a compact dPIE
galaxy at z = 1.0), which ``mode="auto"`` tabulates like a Lenstool model; the slow test compares the four
science targets behind their Lenstool models, tabulated against direct tracing.
"""
import json

import numpy as np
import pytest

from hilens_infer import random as hrandom
from hilens_infer import simulate as S
from hilens_infer.cosmology import PLANCK15
from hilens_infer.errors import InputError
from hilens_infer.lens.multiplane import MultiPlaneLens
from hilens_infer.lens.parametric import parse_lens_spec
from hilens_infer.lens.tabulated import (LensTabulation, TabulatedLens, should_tabulate, tabulate_lens,
                                         tabulated_for_source)
from hilens_infer.raytrace import GridSettings
from hilens_infer.simulate.priors import NuisancePriors
from hilens_infer.sources import Source

RA, DEC = 39.97134, -1.58226
MAIN = parse_lens_spec(f"sie:theta_e=25,q=0.7,pa=40,core=1.5,ra={RA},dec={DEC},z=0.375+shear:gamma=0.05,pa=10")
GAL = parse_lens_spec(f"dpie:v_disp=180,e=0.2,pa=-20,core=0.05,cut=15,ra={RA + 12 / 3600},dec={DEC - 25 / 3600},"
                      f"z=1.0", frame=MAIN.frame)
TWO = MultiPlaneLens([MAIN, GAL], name="two-plane test lens", cosmology=PLANCK15)
ZS = 2.0
# source 4" from the cluster centre: several images, one near the galaxy
CENTRE = (1.5, -3.5)
FAST = GridSettings(pixel_arcsec=0.2, search_half_size_arcsec=60, min_pixels_per_thickness=0.125)


def _draws(n, seed=0):
    rng = hrandom.rng(seed)
    return {"log_mhi": rng.uniform(9.0, 9.5, n), "r_c": np.exp(rng.normal(-0.1, 0.3, n)),
            "inc_deg": np.concatenate([[72.0], rng.uniform(20, 72, n - 1)]), "pa_deg": rng.uniform(0, 180, n)}


def test_auto_mode_picks_slow_models_only(tmp_path):
    auto = LensTabulation()
    assert should_tabulate(TWO, auto) and not should_tabulate(MAIN, auto)
    assert should_tabulate(MAIN, LensTabulation(mode="always"))
    assert not should_tabulate(TWO, LensTabulation(mode="direct")) and not should_tabulate(TWO, None)
    with pytest.raises(InputError, match="mode"):
        LensTabulation(mode="fast")
    with pytest.raises(InputError, match="pixel_arcsec"):
        LensTabulation(pixel_arcsec=0.0)
    # a model with linear_efficiency: the D_LS/D_S = 1 deflection, one table for every redshift
    t = tabulate_lens(MAIN, (-2, 2, -2, 2), pixel_arcsec=0.5, cache_dir=tmp_path)
    assert t.z_source is None and t.shape == (9, 9)
    for z in (0.8, 3.0):
        assert t.linear_efficiency(z, PLANCK15) == pytest.approx(MAIN.linear_efficiency(z, PLANCK15))
    with pytest.raises(InputError, match="z_source"):
        tabulate_lens(TWO, (-2, 2, -2, 2), pixel_arcsec=0.5, cache_dir=tmp_path)


def test_table_is_exact_at_nodes_falls_back_outside_and_refuses_other_redshifts(tmp_path):
    t = tabulate_lens(TWO, (-10, 10, -12, 8), ZS, pixel_arcsec=0.1, cosmology=PLANCK15, cache_dir=tmp_path,
                      outer_box=(-30, 30, -30, 30), outer_pixel_arcsec=0.5)
    rng = hrandom.rng(1)
    n_in = 2000
    # off-node points inside the fine box, outer-table nodes outside it, other points outside it
    x = np.concatenate([rng.uniform(-9.5, 9.5, n_in), [-20.0, 25.5, 13.0, -29.5], [15.123, -27.77]])
    y = np.concatenate([rng.uniform(-11.5, 7.5, n_in), [-20.0, 14.5, 22.0, 29.0], [3.3, -13.01]])
    ax, ay = t.host_deflection(x, y)
    ex, ey = (np.asarray(a) for a in TWO.effective_deflection_arcsec(x, y, ZS, PLANCK15))
    err = np.hypot(ax - ex, ay - ey)
    # inside: the Keys interpolation error, O(h^3) (h = 0.1") away from the galaxy core; alpha itself is ~25"
    assert np.max(err[:n_in]) < 2e-3, np.max(err[:n_in])
    assert np.max(err[n_in:]) < 1e-9, err[n_in:]          # outside: exact (outer nodes, or the model)
    # the jit-able path: the table for a call entirely inside, the model for a call that leaves the box
    inside, leaves = [0, 1], [0, n_in + 4]
    np.testing.assert_allclose(np.asarray(t.deflection_arcsec(x[inside], y[inside])[0]), ax[inside], atol=1e-12)
    np.testing.assert_allclose(np.asarray(t.deflection_arcsec(x[leaves], y[leaves])[0]), ex[leaves], atol=1e-9)
    # two planes: the table is the effective deflection of one redshift and cosmology only
    assert t.linear_efficiency(ZS, PLANCK15) == pytest.approx(float(PLANCK15.lens_efficiency(0.375, ZS)))
    with pytest.raises(InputError, match="z_source = 2"):
        t.source_positions(0.0, 0.0, 1.5, PLANCK15)
    # the second request reads the disk cache
    again = tabulate_lens(TWO, (-10, 10, -12, 8), ZS, pixel_arcsec=0.1, cosmology=PLANCK15, cache_dir=tmp_path)
    assert again.info["hit"] and not t.info["hit"] and again.info["key"] == t.info["key"]


def test_simulated_mu_through_table_matches_direct_tracing(tmp_path):
    """mu_HI of disks traced through the table equals direct tracing to <= 1e-3 (the issue's budget), with
    the grids like for like (same settings, search box and pixel levels)."""
    d = _draws(4)
    kw = dict(settings=FAST, cosmology=PLANCK15, nuisance=NuisancePriors(), log_mhi_range=(9.0, 9.5), q_min=0.3)
    # nodes every 0.15" (coarser than the default 0.1"), incommensurate with the 0.2"/2^k pixel lattice: every
    # ray but a few is interpolated
    tab = LensTabulation(pixel_arcsec=0.15, cache_dir=str(tmp_path))
    tm = {}
    r_tab = S.magnify_draws(TWO, ZS, CENTRE, d, cache_key=("tab",), tabulation=tab, timings=tm, **kw)
    r_dir = S.magnify_draws(TWO, ZS, CENTRE, d, cache_key=("direct",), tabulation=LensTabulation(mode="direct"),
                            **kw)
    assert r_dir["tabulation"] is None
    rec = r_tab["tabulation"]
    assert rec["pixel_arcsec"] == 0.15 and rec["interpolation"] == "bicubic" and rec["z_source"] == ZS
    assert [g["pixel_arcsec"] for g in r_tab["grids"]] == [g["pixel_arcsec"] for g in r_dir["grids"]]
    assert [g["n_rays"] for g in r_tab["grids"]] == pytest.approx([g["n_rays"] for g in r_dir["grids"]], rel=1e-2)
    err = r_tab["mu"] / r_dir["mu"] - 1
    assert np.max(np.abs(err)) <= 1e-3, err
    assert tm["tabulate_s"] > 0
    # every ray of the image region lies in the fine table: the box holds the images of the largest disk
    lens, _ = tabulated_for_source(TWO, ZS, CENTRE, 1.0, (0.0, -4.0), 60.0, tab, PLANCK15)
    assert isinstance(lens, TabulatedLens)
    x0, x1, y0, y1 = rec["box_arcsec"]
    assert x1 - x0 < 120 and y1 - y0 < 120          # smaller than the search box


def test_simulation_set_records_the_table_and_direct_option(tmp_path, monkeypatch):
    monkeypatch.setenv("HILENS_CACHE", str(tmp_path))      # the default cache directory of the tables
    src = Source(name="behind-two-planes", z=ZS, ra_deg=RA + CENTRE[0] / 3600 / np.cos(np.radians(DEC)),
                 dec_deg=DEC + CENTRE[1] / 3600)
    cfg = S.SimulationConfig(n=4, chunk=4, prior="uniform:9,9.5", settings=FAST, position="stored")
    ds = S.simulate(src, "two-plane", cfg, lens=TWO)
    assert ds.attrs["lens_tabulation"] == "tabulated"
    rec = json.loads(ds.attrs["lens_tabulation_json"])
    assert rec["settings"]["mode"] == "auto" and rec["table"]["pixel_arcsec"] == cfg.tabulation.pixel_arcsec
    assert len(rec["table"]["cache_key"]) == 64 and rec["table"]["z_source"] == ZS
    # the direct reference is another configuration: chunks of one never resume the other
    direct = S.SimulationConfig(n=4, chunk=4, prior="uniform:9,9.5", settings=FAST, position="stored",
                                tabulation=LensTabulation(mode="direct"))
    assert S.config_hash(src, "two-plane", None, direct, None) != S.config_hash(src, "two-plane", None, cfg, None)
    assert ds.attrs["config_hash"] == S.config_hash(src, "two-plane", None, cfg, None)
    with pytest.raises(InputError, match="tabulation"):
        S.SimulationConfig(tabulation="direct")


def test_cli_direct_and_table_pixel_reach_the_configuration(tmp_path):
    from hilens_infer.cli import build_parser
    from hilens_infer.workflows.simulate import simulation_config

    def _config(argv):
        a = build_parser().parse_args(argv)
        return simulation_config(a.n, a.prior, a.chunk, a.seed, a.realisations, a.position, pixel=a.pixel,
                                 supersample=a.supersample, search_half_size=a.search_half_size, direct=a.direct,
                                 table_pixel=a.table_pixel)

    base = ["simulate", "demo-source", "--lens", "abell370-cats-v4", "--out", str(tmp_path / "o")]
    assert _config(base).tabulation == LensTabulation()
    cfg = _config(base + ["--direct"])
    assert cfg.tabulation.mode == "direct"
    assert _config(base + ["--table-pixel", "0.05"]).tabulation.pixel_arcsec == 0.05


# the four science targets (models/sources) behind their Lenstool models
TARGETS = [("a370-great-arc", "abell370-cats-v4"), ("a370-triple-z1.06", "abell370-cats-v4"),
           ("as1063-triple-z1.43", "abells1063-cats-gold"), ("a2744-triple-z1.69", "abell2744-cats")]
# pixels 0.17"/2^k: off the 0.1" table nodes (the default levels 0.4/0.2/0.1" put pixel centres on nodes, so
# this is the stricter case); q >= 0.3 keeps the direct reference to four levels
TARGET_SETTINGS = GridSettings(pixel_arcsec=0.17, max_pixel_arcsec=0.34)


@pytest.mark.slow
@pytest.mark.parametrize("source,lens_name", TARGETS)
def test_science_targets_mu_through_table_within_1e3_of_direct(shared_data, tmp_path, source, lens_name):
    """Issue 10 item 5: mu_HI through the 0.1" bicubic table vs direct tracing, max |d mu| / mu <= 1e-3,
    log M_HI 9-10 at inclinations 30-72 deg (the grids like for like: same settings, search box, levels)."""
    import time

    from hilens_infer.lens.registry import load_lens
    from hilens_infer.sources import load_source

    lens = load_lens(lens_name)
    src = load_source(source)
    centre = src.source_offsets(lens, PLANCK15, "auto")
    M, inc = np.meshgrid([9.0, 9.5, 10.0], [30.0, 72.0])
    n = M.size
    rng = hrandom.rng(5)
    d = {"log_mhi": M.ravel(), "r_c": np.exp(rng.normal(-0.1, 0.3, n)), "inc_deg": inc.ravel(),
         "pa_deg": rng.uniform(0, 180, n)}
    kw = dict(settings=TARGET_SETTINGS, cosmology=PLANCK15, nuisance=NuisancePriors(), log_mhi_range=(9.0, 10.0),
              q_min=0.3)
    t0 = time.perf_counter()
    r_dir = S.magnify_draws(lens, src.z, centre, d, tabulation=LensTabulation(mode="direct"), **kw)
    t1 = time.perf_counter()
    tm = {}
    r_tab = S.magnify_draws(lens, src.z, centre, d, tabulation=LensTabulation(cache_dir=str(tmp_path)), timings=tm,
                            **kw)
    t2 = time.perf_counter()
    assert r_tab["tabulation"] is not None and r_tab["tabulation"]["pixel_arcsec"] == 0.1
    assert [g["pixel_arcsec"] for g in r_tab["grids"]] == [g["pixel_arcsec"] for g in r_dir["grids"]]
    err = r_tab["mu"] / r_dir["mu"] - 1
    print(f"{source} / {lens_name}: max |d mu|/mu = {np.max(np.abs(err)):.2e} (mu {r_dir['mu'].min():.2f}-"
          f"{r_dir['mu'].max():.2f}); direct {t1 - t0:.1f} s, tabulated {t2 - t1:.1f} s of which tabulation "
          f"{tm['tabulate_s']:.1f} s ({r_tab['tabulation']['n_evaluated']} model evaluations)")
    assert np.max(np.abs(err)) <= 1e-3, err
