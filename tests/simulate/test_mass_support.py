"""The mass range a finite lens-model field supports (issue 10: a map must not be refused when most of the prior
fits, and the prior must never be cut silently)."""
import warnings

import numpy as np
import pytest

from hilens_infer.errors import FootprintError


@pytest.fixture(scope="module")
def small_maps(tmp_path_factory):
    """The analytic demo cluster written as HFF maps cut to 60" and 90" fields (0.5" pixels)."""
    from hilens_infer.lens.deflection_map import write_hff_maps
    from hilens_infer.lens.registry import load_lens

    lens = load_lens("demo-cluster")
    out = {}
    for size in (60.0, 90.0):
        f = write_hff_maps(lens, tmp_path_factory.mktemp(f"map{int(size)}"), "demo", 0.5, size)
        out[size] = load_lens(f"{f['x-arcsec-deflect']},{f['y-arcsec-deflect']}", lens.z_lens)
    return out


def test_reach_is_the_grid_builders_own_edge(small_maps):
    """A source circle inside the reach builds; one 15 % beyond it reaches the map's edge (the builder's test)."""
    from hilens_infer.raytrace import GridSettings, build_source_plane_grid
    from hilens_infer.raytrace.reach import footprint_reach_arcsec
    from hilens_infer.sources import load_source

    lens = small_maps[90.0]
    src = load_source("demo-source")
    c = src.source_offsets(lens)
    reach = footprint_reach_arcsec(lens, src.z, c)
    assert 5.0 < reach < 45.0                       # the 90" field is smaller than the cluster's image region
    st = GridSettings(pixel_arcsec=0.4, coarse_pixel_arcsec=1.0, search_half_size_arcsec=200.0, refine=False)
    g = build_source_plane_grid(lens, src.z, c, 0.95 * reach, st)
    assert g.n_pixels > 0
    with pytest.raises(FootprintError, match="edge of the lens model's footprint"):
        build_source_plane_grid(lens, src.z, c, 1.15 * reach, st)


def test_a_small_field_cuts_the_prior_openly(small_maps):
    """uniform:8,11 on a 90" field: drawn over log M_HI <= the supported maximum, with a warning and the attributes
    that say so; the largest disks of that range fit (the simulation runs); a 60" field cannot hold 9.5-11."""
    from hilens_infer.raytrace import FAST_GRID_SETTINGS
    from hilens_infer.errors import FootprintWarning
    from hilens_infer.simulate import MassPrior, SimulationConfig, simulate
    from hilens_infer.simulate.support import mass_support
    from hilens_infer.sources import load_source

    src = load_source("demo-source")
    cfg = SimulationConfig(n=24, prior="uniform:8,11", chunk=24, seed=3, settings=FAST_GRID_SETTINGS)
    with pytest.warns(FootprintWarning, match="is drawn over log M_HI <="):
        ds = simulate(src, "map90", cfg, lens=small_maps[90.0])
    top = float(ds.attrs["log_mhi_supported_max"])
    assert 8.5 < top < 11.0
    assert ds.attrs["prior"] == f"uniform:8,{top:.10g}" and ds.attrs["prior_requested"] == "uniform:8,11"
    assert float(ds["log_mhi"].max()) <= top and np.all(np.isfinite(ds["mu"].values))
    # a normal prior is truncated there instead of narrowed
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FootprintWarning)
        s = mass_support(small_maps[90.0], src.z, src.source_offsets(small_maps[90.0]),
                         MassPrior.parse("normal:9.8,0.4"), FAST_GRID_SETTINGS)
    assert s.truncated and s.prior.kind == "normal" and s.prior.log_mhi_max == s.log_mhi_max
    assert s.prior.support()[1] == s.log_mhi_max
    with pytest.raises(FootprintError, match="use a map with a larger field"):
        mass_support(small_maps[60.0], src.z, src.source_offsets(small_maps[60.0]),
                     MassPrior.parse("uniform:9.5,11"), FAST_GRID_SETTINGS)


def test_supported_maximum_equals_the_full_40_step_bisection(small_maps):
    """The bisection stops once both ends round down to the same 0.01 dex: the supported maximum equals that of
    the full 40 steps (computed here), for several positions and priors of a map too small for the prior."""
    import math

    from hilens_infer.cosmology import default_cosmology
    from hilens_infer.raytrace import GridSettings
    from hilens_infer.raytrace.reach import REACH_MARGIN, footprint_reach_arcsec
    from hilens_infer.simulate import MassPrior
    from hilens_infer.simulate import support as S
    from hilens_infer.simulate.priors import NuisancePriors

    lens = small_maps[90.0]
    st, nz, cosmo = GridSettings(), NuisancePriors(), default_cosmology()
    checked = 0
    for (x, y), z, spec in [((0.0, 3.0), 1.0, "uniform:8,11"), ((5.0, -4.0), 2.2, "normal:9.5,0.4"),
                            ((-8.0, 6.0), 0.7, "uniform:7.5,11.5")]:
        prior = MassPrior.parse(spec)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            got = S.mass_support(lens, z, (x, y), prior, st, nz, cosmo)
        lo, hi = prior.support()
        kpa = float(cosmo.kpc_per_arcsec(z))
        usable = REACH_MARGIN * footprint_reach_arcsec(lens, z, (x, y), st.coarse_pixel_arcsec, cosmo)
        if S._radius_arcsec(lo, hi, nz, kpa, st.tail_fraction) <= usable:
            assert got.log_mhi_max is None
            continue
        a, b = lo, hi
        for _ in range(40):
            m = 0.5 * (a + b)
            a, b = (m, b) if S._radius_arcsec(lo, m, nz, kpa, st.tail_fraction) <= usable else (a, m)
        assert got.log_mhi_max == math.floor(a * 100.0 + 1e-9) / 100.0
        checked += 1
    assert checked >= 2
