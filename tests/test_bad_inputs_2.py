"""Faulty or awkward inputs, round two (issue 23): each case is a row of ``docs/bad-inputs.md`` (its second table),
kept the same as the table by ``test_bad_inputs.py::test_doc_table_lists_every_case``. Every case fails before
any tracing or sampling, or checks that a valid input now gives the right result.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from hilens_infer import random as hrandom
from hilens_infer.errors import FileFormatError, InputError
from test_bad_inputs import Case, _cli_exit2, _raises

_WX = "hff_williams_v4/hlsp_frontier_model_{}_williams_v4_{}-arcsec-deflect.fits"


# ---- analytic HFF maps ----------------------------------------------------------------------
def write_analytic_hff(d: Path, kind: str, n: int, pix: float, dec: float = -30.0, dtype=np.float32,
                       core: float = 0.0, theta_e: float = 20.0, tag: str = "", swap: bool = False,
                       flip: bool = False):
    """An analytic lens (``sis``, ``pm`` point mass, ``nfw``-like) centred on an n x n HFF pair [arcsec along
    the pixel axes]; a radial deflection a(r) (x, y) / r is a gradient whatever a(r). ``swap``/``flip``: the
    x and y files exchanged, or the x component's sign flipped (not a deflection field)."""
    c = (n - 1) / 2.0
    j, i = np.mgrid[0:n, 0:n].astype(float)
    x, y = (i - c) * pix, (j - c) * pix
    r = np.hypot(x, y)
    if kind == "sis":
        s = np.sqrt(r ** 2 + core ** 2)
        a = np.where(s > 0, theta_e / np.where(s > 0, s, 1.0), 0.0)
    elif kind == "pm":
        r2 = r ** 2 + core ** 2
        a = np.where(r2 > 0, theta_e ** 2 / np.where(r2 > 0, r2, 1.0), 0.0)
    else:  # cuspy NFW-like enclosed mass ~ r^2 log(1 + rs/r)... any smooth a(r) r is a gradient
        rs = 60.0
        rr = np.where(r > 0, r, 1.0)
        a = np.where(r > 0, theta_e * np.log1p(rr / rs) * rs / rr / rr, 0.0)
    ax, ay = a * x, a * y
    if flip:
        ax = -ax
    if swap:
        ax, ay = ay, ax
    h = fits.Header()
    h["CTYPE1"], h["CTYPE2"] = "RA---TAN", "DEC--TAN"
    h["CRPIX1"], h["CRPIX2"] = c + 1, c + 1
    h["CRVAL1"], h["CRVAL2"] = 40.0, dec
    h["CDELT1"], h["CDELT2"] = -pix / 3600, pix / 3600
    h["CUNIT1"], h["CUNIT2"] = "deg", "deg"
    px, py = d / f"{kind}{tag}_a.fits", d / f"{kind}{tag}_b.fits"   # names that say nothing about the axis
    fits.PrimaryHDU(ax.astype(dtype), header=h).writeto(px, overwrite=True)
    fits.PrimaryHDU(ay.astype(dtype), header=h).writeto(py, overwrite=True)
    return px, py


def _ratios(fn):
    """Run ``fn`` recording every curl_ratio the map reader computes; returns (result or exception, ratios)."""
    from hilens_infer.lens.deflection_map import model as R
    seen, orig = [], R.curl_ratio

    def rec(*a, **k):
        v = orig(*a, **k)
        seen.append(v)
        return v
    R.curl_ratio = rec
    try:
        try:
            out = fn()
        except FileFormatError as exc:
            out = exc
    finally:
        R.curl_ratio = orig
    return out, seen


ANALYTIC = [("sis", 500, 0.2, -30.0, np.float32, 0.0), ("sis", 1500, 0.06, -30.0, np.float32, 0.0),
            ("sis", 3000, 0.03, 10.0, np.float32, 0.0), ("sis", 500, 0.2, -30.0, np.float32, 0.2),
            ("pm", 500, 0.2, -30.0, np.float32, 0.0), ("pm", 800, 0.1, 80.0, np.float64, 0.0),
            ("nfw", 500, 0.2, -30.0, np.float32, 0.0), ("nfw", 600, 0.1, 85.0, np.float64, 0.0),
            ("sis", 501, 0.2, 0.0, np.float64, 0.0), ("sis", 500, 0.2, 89.0, np.float32, 0.0)]


def _analytic_margin(tmp, cases):
    from hilens_infer.lens.deflection_map import read_hff_maps
    from hilens_infer.lens.deflection_map.model import GRADIENT_TOLERANCE as TOL
    good, bad = [], []
    for k, (kind, n, pix, dec, dt, core) in enumerate(cases):
        pa = write_analytic_hff(tmp, kind, n, pix, dec, dt, core, tag=str(k))
        out, r = _ratios(lambda: read_hff_maps(*pa, 0.375, unit="arcsec"))
        assert not isinstance(out, Exception), (kind, n, dec, dt, core, out)
        good.append(r[0])
        for sw, fl in ((True, False), (False, True)):
            pb = write_analytic_hff(tmp, kind, n, pix, dec, dt, core, tag=f"{k}x", swap=sw, flip=fl)
            out, r = _ratios(lambda: read_hff_maps(*pb, 0.375, unit="arcsec"))
            assert isinstance(out, FileFormatError) and re.search("swapped|not a deflection field", str(out)), out
            bad.append(r[0])
    # the margin on both sides: valid fields >= 100x below the threshold, swapped/flipped >= 10x above
    assert max(good) < TOL / 100, good
    assert min(bad) > 10 * TOL, bad


def case_hff_analytic(tmp, shared, capsys):
    _analytic_margin(tmp, ANALYTIC)


def case_hff_real_swapped_margin(tmp, shared, capsys):
    import shutil

    from hilens_infer.lens.deflection_map import read_hff_maps
    from hilens_infer.lens.deflection_map.model import GRADIENT_TOLERANCE as TOL
    good, bad = [], []
    for cl in ("abell370", "abells1063", "abell2744"):
        x, y = (shared / _WX.format(cl, a) for a in "xy")
        out, r = _ratios(lambda: read_hff_maps(x, y, 0.375))
        assert not isinstance(out, Exception), out
        good.append(r[0])
        a, b = tmp / f"{cl}_a.fits", tmp / f"{cl}_b.fits"
        shutil.copy(y, a)
        shutil.copy(x, b)
        out, r = _ratios(lambda: read_hff_maps(a, b, 0.375, unit="arcsec"))
        assert isinstance(out, FileFormatError) and "look swapped" in str(out), out
        bad.append(r[0])
        with fits.open(x) as h:
            fits.PrimaryHDU(-np.asarray(h[0].data), header=h[0].header).writeto(a, overwrite=True)
        shutil.copy(y, b)
        out, r = _ratios(lambda: read_hff_maps(a, b, 0.375, unit="arcsec"))
        assert isinstance(out, FileFormatError) and "not a deflection field" in str(out), out
        bad.append(r[0])
    assert max(good) < TOL / 100 and min(bad) > 10 * TOL, (good, bad)


@pytest.mark.slow
def test_hff_analytic_6000px(tmp_path):
    """The largest size the issue names (6000^2 px, float32, singular SIS and point mass): accepted, with the margin."""
    _analytic_margin(tmp_path, [("sis", 6000, 0.03, -30.0, np.float32, 0.0)])


# ---- population table -----------------------------------------------------------------------
_HEADER = "source,emulators,flux_jyhz,sigma_jyhz,upper_limit,log_mstar_im,err_log_mstar_im,mu_im,err_mu_im,z\n"


def _pop_table(tmp, rows=None, z_emu=1.0, encoding="utf-8", name="table.csv"):
    from hilens_infer.population.simulate import gaussian_emulator
    e = tmp / "emu.json"
    if not e.exists():
        gaussian_emulator(0.6, 0.2, z_source=z_emu, name="g").save(e)
    rows = rows if rows is not None else ["A,emu.json,0.5,0.1,false,10.2,0.1,4.0,0.4,1.0",
                                          "B,emu.json,0.3,0.1,false,9.8,0.1,4.0,0.4,1.0",
                                          "C,emu.json,0.2,0.1,true,9.9,0.1,4.0,0.4,1.0"]
    p = tmp / name
    p.write_bytes((_HEADER + "\n".join(rows) + "\n").encode(encoding))
    return p


def case_pop_duplicate(tmp, shared, capsys):
    from hilens_infer.population import read_population_table
    a = "A,emu.json,0.5,0.1,false,10.2,0.1,4.0,0.4,1.0"
    p = _pop_table(tmp, [a, "B,emu.json,0.3,0.1,false,9.8,0.1,4.0,0.4,1.0", a, a])
    _raises(FileFormatError, r"table.csv:4: source 'A' is given again \(first on line 2\)",
            lambda: read_population_table(p))
    p = _pop_table(tmp, [a, "A,emu.json,0.3,0.1,false,9.8,0.1,4.0,0.4,1.0"])      # two rows, one source id
    _raises(FileFormatError, r"table.csv:3: source 'A' is given again", lambda: read_population_table(p))
    s = read_population_table(_pop_table(tmp))                                   # in memory too
    _raises(InputError, r"source 'A' is given twice", lambda: s.subset([0, 1, 0]))


def case_pop_z_mismatch(tmp, shared, capsys):
    from hilens_infer.population import read_population_table
    rows = [r.replace(",1.0", ",0.5") for r in ("A,emu.json,0.5,0.1,false,10.2,0.1,4.0,0.4,1.0",
                                                "B,emu.json,0.3,0.1,false,9.8,0.1,4.0,0.4,1.0")]
    p = _pop_table(tmp, rows)
    _raises(FileFormatError, r"table.csv:2: column 'z' of source 'A': z = 0.5 differs from the z_source = 1 its "
                             r"emulator .*was fitted at", lambda: read_population_table(p))


def case_pop_negative_limit(tmp, shared, capsys):
    from hilens_infer.population import read_population_table
    p = _pop_table(tmp, ["A,emu.json,0.5,0.1,false,10.2,0.1,4.0,0.4,1.0",
                         "B,emu.json,-0.3,0.1,true,9.8,0.1,4.0,0.4,1.0"])
    _raises(FileFormatError, r"table.csv:3: column 'flux_jyhz': an upper limit's flux is the limit S_lim and must "
                             r"be > 0, got -0.3", lambda: read_population_table(p))
    # a forced (not upper-limit) flux may be negative
    read_population_table(_pop_table(tmp, ["A,emu.json,-0.5,0.1,false,10.2,0.1,4.0,0.4,1.0"], name="ok.csv"))


def case_table_bom(tmp, shared, capsys):
    from hilens_infer.population import read_population_table
    ref = read_population_table(_pop_table(tmp))
    for enc in ("utf-8-sig", "utf-16"):
        s = read_population_table(_pop_table(tmp, encoding=enc, name=f"{enc}.csv"))
        assert s.names == ref.names and np.array_equal(s.flux_jyhz, ref.flux_jyhz)
        assert np.array_equal(s.upper_limit, ref.upper_limit)


def case_emulators_simset(tmp, shared, capsys):
    import jax

    from hilens_infer.emulator import load_emulator
    from hilens_infer.simset import synthetic_simset
    from hilens_infer.simulate.files import write_chunk
    p = write_chunk(synthetic_simset(hrandom.key(4), 20, seed=4), tmp / "s__t__c0000.nc")
    _raises(FileFormatError, r"s__t__c0000.nc: this is a netCDF-4/HDF5 file \(a SimulationSet chunk, or a "
                             r"posterior\), not an emulator JSON file \(hilens emulate writes them\)",
            lambda: load_emulator(p))
    _cli_exit_err(["reconstruct", "--emulators", str(p), "--flux", "1", "--sigma", "0.2", "--prior", "loguniform:7,11",
                   "--out", str(tmp / "post.nc")], r"not an emulator JSON file", capsys)


def _cli_exit_err(argv, pattern, capsys, code=None):
    """The CLI returns (or exits with) a non-zero code and prints ``pattern`` on stderr, without a traceback."""
    from hilens_infer.cli import main
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err
    assert rc not in (0, None) and (code is None or rc == code), (rc, err)
    assert re.search(pattern, err), err
    assert "Traceback" not in err, err


def case_emulator_shapes(tmp, shared, capsys):
    from hilens_infer.emulator import Emulator, clamped_knots
    k = clamped_knots(2, 3)
    nb = len(k) - 4
    _raises(InputError, r"Emulator: coefficient arrays must all be \(n_basis=6, K\); got \(5, 1\)",
            lambda: Emulator(np.zeros((nb - 1, 1)), np.zeros((nb, 1)), np.zeros((nb, 1)), k, 3, 7.0, 11.0, 0.5,
                             1.0, 1e-3, {"z_source": 1.0}, {}))
    _raises(InputError, r"Emulator: mhi_range must be finite and increasing",
            lambda: Emulator(np.zeros((nb, 1)), np.zeros((nb, 1)), np.zeros((nb, 1)), k, 3, 11.0, 7.0, 0.5,
                             1.0, 1e-3, {}, {}))


# ---- multiple-image catalogues and lens commands --------------------------------------------
_GOLD = "hff_lenstool/abells1063/cats_gold/"


def _edited_catalogue(shared, tmp, edit):
    lines = (shared / _GOLD / "mul_gold.cat").read_text().splitlines()
    p = tmp / "mul.cat"
    p.write_text("\n".join(edit(lines)) + "\n")
    return p


def case_images_two_z(tmp, shared, capsys):
    from hilens_infer.lens.lenstool import read_image_catalogue

    def second_z(lines):
        t = lines[1].split()
        t[6] = "2.5"
        return [lines[0], " ".join(t)] + lines[2:]
    for order in (lambda ls: ls, lambda ls: [ls[1], ls[0]] + ls[2:]):       # either line order
        p = _edited_catalogue(shared, tmp, lambda ls: order(second_z(ls)))
        _raises(FileFormatError, r"mul.cat:[12]: system '1': image '1.\d' \(line \d\) has z = 1.2279, image "
                                 r"'1.2' \(line \d\) z = 2.5; the images of one system share one source redshift",
                lambda: read_image_catalogue(p))


def case_images_ra_hours(tmp, shared, capsys):
    from hilens_infer.lens.lenstool import read_image_catalogue

    def hours(lines):
        t = lines[2].split()
        t[1] = f"{float(t[1]) / 15:.6f}"
        return lines[:2] + [" ".join(t)] + lines[3:]
    p = _edited_catalogue(shared, tmp, hours)
    _raises(FileFormatError, r"mul.cat:3: image '1.3' at \(RA, Dec\) = \(22.8124, -44.5212\) deg is .* deg from the "
                             r"other images .*written in hours, its RA would be 342.186",
            lambda: read_image_catalogue(p))


def case_chi2_pos_no_sigma(tmp, shared, capsys):
    import shutil

    from hilens_infer.cli import main
    shutil.copy(shared / _GOLD / "best.par", tmp / "best.par")          # no bestopt.par beside it
    assert main(["lens", "check-images", str(tmp / "best.par"), str(shared / _GOLD / "mul_gold.cat"),
                 "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["chi2_pos"] is None and "positional errors are unknown" in d["chi2_pos_note"]
    assert "--sigma-pos" in d["chi2_pos_note"]


def case_lens_info_hff(tmp, shared, capsys):
    _cli_exit_err(["lens", "info", "X.fits,Y.fits"], r"'X.fits,Y.fits' looks like an HFF deflection-map pair, not a "
                                                     r"Lenstool model", capsys)
    assert "--z-lens" not in capsys.readouterr().err


# ---- SimulationSet chunks ---------------------------------------------------------------------
def case_emulate_duplicate_chunks(tmp, shared, capsys):
    import shutil

    import jax

    from hilens_infer.simset import DuplicateChunkWarning, open_simsets, synthetic_simset
    from hilens_infer.simulate.files import write_chunk
    ds = synthetic_simset(hrandom.key(1), 60, seed=1)
    ps = [write_chunk(ds.isel(draw=slice(30 * k, 30 * (k + 1))), tmp / f"s__t__c{k:04d}.nc") for k in range(2)]
    (tmp / "copy").mkdir()
    shutil.copy(ps[0], tmp / "copy" / "again.nc")
    with pytest.warns(DuplicateChunkWarning, match=r"3 SimulationSet chunk\(s\) given more than once, read once: "
                                                   r".*s__t__c0000.nc \(the same draws as .*s__t__c0000.nc\)"):
        out = open_simsets(ps + ps + [tmp / "copy" / "again.nc"])      # a repeated glob, and a renamed copy
    assert out.sizes["draw"] == 60 and out.attrs["n_chunks"] == 2
    # a copy in a subfolder is not read when the folder is given (documented)
    assert open_simsets(tmp).sizes["draw"] == 60


# ---- reconstruct with one chain ---------------------------------------------------------------
def case_reconstruct_one_chain(tmp, shared, capsys):
    """The lane layout of the sampler for C = 1 and 2 chains, with the compiled NUTS runner replaced by one that
    returns its per-lane arguments (no compilation): a per-source array must reach every chain's lane."""
    import jax.numpy as jnp

    from hilens_infer.infer import sampler as S
    orig = S._nuts_runner
    S._nuts_runner = lambda *a, **k: (lambda keys, init, gargs: gargs)
    try:
        for c in (1, 2):
            g = 3
            keys = jnp.zeros((g, c, 2))
            gargs = (jnp.arange(g * 4.0).reshape(g, 4),)             # one row per source (group)
            out = S.run_lanes(("m", 1, 1, 0.8, 4, True), keys, {"x": jnp.zeros((g, c))}, gargs, block_lanes=c)
            assert out[0].shape == (g, c, 4), (c, out[0].shape)
            assert np.array_equal(out[0][:, 0], np.asarray(gargs[0])), c
    finally:
        S._nuts_runner = orig


@pytest.mark.slow
def test_reconstruct_one_chain_end_to_end():
    """``reconstruct(num_chains=1)`` (the CLI's ``--chains 1``) samples and summarises (NUTS compiled once, 5+5
    draws; ~25 s); r_hat is reported as not applicable rather than as a failure."""
    import warnings

    from hilens_infer import infer
    from hilens_infer.population.simulate import gaussian_emulator
    e = gaussian_emulator(0.6, 0.2, z_source=1.0, name="g")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        idata = infer.reconstruct([e], 1.0, 0.2, infer.parse_prior("loguniform:7,11"), num_chains=1, num_warmup=5,
                                  num_samples=5, parametrisation="mass", num_prior_samples=5, engine="nuts")
    assert idata.posterior.sizes["chain"] == 1 and np.isfinite(infer.summarize(idata)[0]["log_mhi_median"])
    assert any("r_hat n/a (one chain)" in str(w.message) for w in caught)


# ---- options checked before any work --------------------------------------------------------
def case_options_at_parse(tmp, shared, capsys):
    out = str(tmp / "o")
    for argv, pat in (
            (["population", "simulate", "--lens", "demo-cluster", "--n-sources", "4", "--relation", "9.4,0.6,nan",
              "--out", out], r"--relation: ALPHA,BETA,SIGMA\[,GAMMA\] must be finite numbers, got '9.4,0.6,nan'"),
            (["population", "simulate", "--lens", "demo-cluster", "--n-sources", "4", "--relation", "9.4,0.6,0.3",
              "--draws", "200", "--out", out], r"--draws must be >= 375 \(the emulator fit needs 375: 300 fitted "
                                               r"after 20 % are held out for its validation\), got 200"),
            (["systematics", "demo-source", "--lens", "sis:theta_e=10", "sis:theta_e=12", "--n", "200", "--out", out],
             r"--n must be >= 375"),
            (["population", "forecast", "t.csv", "--hours", "50", "--repeats", "0", "--out", out],
             r"--repeats must be >= 1, got 0"),
            (["population", "forecast", "t.csv", "--hours", "50", "--relation", "9.4,0.6,nan", "--out", out],
             r"--relation: .* must be finite numbers"),
            (["population", "forecast", "t.csv", "--hours", "50,nan", "--out", out],
             r"--hours: positive finite numbers expected")):
        _cli_exit2(argv, pat, capsys)
    # the Python API names its own arguments, and checks before the output folder is made
    from hilens_infer.population.simulate import simulate_population
    _raises(InputError, r"relation must be .*finite numbers", lambda: simulate_population(
        "demo-cluster", 4, (9.4, 0.6, float("nan")), tmp / "py"))
    _raises(InputError, r"draws must be >= 375 per position", lambda: simulate_population(
        "demo-cluster", 4, (9.4, 0.6, 0.3), tmp / "py", draws=200))
    assert not (tmp / "py").exists()
    from hilens_infer.calibration.prepare import prepare_emulator
    _raises(InputError, r"n = 200 draws are too few: the emulator fit needs >= 375 simulated draws",
            lambda: prepare_emulator("demo-source", "demo-cluster", n=200))


def case_env_cache_mb(tmp, shared, capsys):
    import os

    from hilens_infer.simulate import gridstore
    old = os.environ.get("HILENS_GRID_CACHE_MB")
    try:
        for bad, pat in (("abc", r"HILENS_GRID_CACHE_MB must be a number of megabytes, got 'abc'"),
                         ("-1", r"HILENS_GRID_CACHE_MB must be >= 0, got '-1'")):
            os.environ["HILENS_GRID_CACHE_MB"] = bad
            _cli_exit_err(["lens", "list"], pat, capsys, code=2)          # any command, before its work
            # the Python API: at the store's first look-up, before a grid is traced (warm or empty cache alike)
            from hilens_infer.lens.registry import load_lens
            from hilens_infer.raytrace import GridSettings
            from hilens_infer.cosmology import Cosmology
            lens = load_lens("sis:theta_e=10", z_lens=0.3)
            _raises(InputError, pat, lambda: gridstore.store_key(lens, 1.0, (0.0, 0.0), 5.0, GridSettings(),
                                                                 Cosmology.planck15()))
    finally:
        if old is None:
            os.environ.pop("HILENS_GRID_CACHE_MB", None)
        else:
            os.environ["HILENS_GRID_CACHE_MB"] = old


# ---- messages that name what the user gave ---------------------------------------------------
_MAG = ["magnify", "--lens", "demo-cluster", "--source-ra", "39.97", "--source-dec", "-1.58", "--z", "1.0",
        "--log-mhi", "9.5", "--inc", "60", "--pa", "30"]


def _opt(argv, name, value):
    a = list(argv)
    if name in a:
        a[a.index(name) + 1] = value
    else:
        a += [name, value]
    return a


def case_magnify_messages(tmp, shared, capsys):
    for name, value, pat in (("--pixel", "5", r"--pixel must lie in \(0, 1\] arcsec"),
                             ("--z", "1e4", r"--z must lie in \(0, 20\], got 10000.0"),
                             ("--log-mhi", "2", r"--log-mhi must lie in \[4, 13\]")):
        _cli_exit_err(_opt(_MAG, name, value), pat, capsys, code=2)
    from hilens_infer.raytrace import GridSettings
    _raises(InputError, r"pixel_arcsec \(the CLI's --pixel\) must be <= coarse_pixel_arcsec = 1 arcsec",
            lambda: GridSettings(pixel_arcsec=5.0))


def case_magnifier_api(tmp, shared, capsys):
    from hilens_infer.simulate.magnifier import Magnifier
    spec = "sis:theta_e=20,ra=39.97134,dec=-1.58226"
    _raises(InputError, r"ra_deg must be a finite number, got nan",
            lambda: Magnifier(spec, z_lens=0.375, z=1.0, ra_deg=float("nan"), dec_deg=-1.58))
    _raises(InputError, r"dec_deg must lie in \[-90, 90\] deg, got 95",
            lambda: Magnifier(spec, z_lens=0.375, z=1.0, ra_deg=39.97, dec_deg=95.0))
    _raises(InputError, r"give both ra_deg and dec_deg", lambda: Magnifier(spec, z_lens=0.375, z=1.0, ra_deg=39.97))
    _raises(InputError, r"z must lie in \(0, 20\]",
            lambda: Magnifier(spec, z_lens=0.375, z=1e4, centre_arcsec=(0.0, 30.0)))
    _raises(InputError, r"log_mhi_range must be \(lo, hi\) with 4 <= lo < hi <= 13",
            lambda: Magnifier(spec, z_lens=0.375, z=1.0, centre_arcsec=(0.0, 30.0), log_mhi_range=(2.0, 11.0)))
    m = Magnifier(spec, z_lens=0.375, z=1.0, centre_arcsec=(0.0, 30.0))
    _raises(InputError, r"log_mhi = 2 is out of range \(log_mhi in \[4, 13\] log10 Msun",
            lambda: m.mu(2.0, inc_deg=60.0, pa_deg=0.0))               # refused before any grid (was: 84 GiB)
    assert m.n_grids == 0


# ---- a damaged stored kernel ------------------------------------------------------------------
_KERNEL_SCRIPT = """
import sys
import numpy as np, jax, jax.numpy as jnp
from hilens_infer import jaxcache
jaxcache.enable()
f = jax.jit(lambda x: jnp.sin(x) * 2.0 + jnp.cumsum(x))
k = jaxcache.stored_kernel("bad-inputs-test", f, np.zeros(64))
print(repr(float(np.asarray(k(np.ones(64)))[-1])))
jaxcache.wait_for_stored_kernels()
"""


def _kernel_run(tmp):
    import os
    import subprocess
    import sys
    env = dict(os.environ, HILENS_JAX_CACHE_DIR=str(tmp / "jax"), JAX_PLATFORMS="cpu")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return subprocess.run([sys.executable, "-c", _KERNEL_SCRIPT], env=env, capture_output=True, text=True,
                          timeout=120)


def case_kernel_bitflip(tmp, shared, capsys):
    first = _kernel_run(tmp)
    assert first.returncode == 0, first.stderr
    files = list((tmp / "jax" / "executables").glob("bad-inputs-test-*.bin"))
    assert len(files) == 1, files
    raw = bytearray(files[0].read_bytes())
    elf = raw.find(b"\x7fELF")                     # the object code inside the serialized executable
    pos = elf + (len(raw) - elf) // 2 if elf >= 0 else len(raw) // 2
    raw[pos] ^= 0x10
    files[0].write_bytes(bytes(raw))
    again = _kernel_run(tmp)                          # the damaged run: no abort, the same numbers
    assert again.returncode == 0, (again.returncode, again.stderr[-2000:])
    assert again.stdout == first.stdout
    # the damaged file was not used: deleted and written again, with a checksum that holds
    from hilens_infer.jaxcache import unpack_executable
    now = files[0].read_bytes()
    assert now != bytes(raw) and unpack_executable(now) is not None


# ---- concurrent runs, another source's folder, Ctrl-C -----------------------------------------
_STORE_SCRIPT = """
import sys
import numpy as np, jax, jax.numpy as jnp
from hilens_infer import jaxcache
from hilens_infer import random as hrandom
from hilens_infer.raytrace import RayTable
from hilens_infer.simulate import gridstore
jaxcache.enable()
rng = hrandom.rng(int(sys.argv[1]))
n = 20000
desc = {"test": "two runs, one cache"}
bad = 0
for i in range(25):
    # both processes write the same grid key (different rays: each a valid table) and read it back at once
    t = RayTable(rng.normal(0, 3, n), rng.normal(0, 3, n), np.where(rng.random(n) < 0.5, 0.25, 1.0), (0.0, 0.0),
                 12.0, 1e-4)
    gridstore.save("k" * 64, desc, {"n_rays": n}, t)
    got = gridstore.load("k" * 64, desc)
    if got is not None and (got[1].n != n or got[0] != {"n_rays": n}):
        bad += 1
f = jax.jit(lambda x: jnp.cos(x) + 1.0)
k = jaxcache.stored_kernel("two-runs", f, np.zeros(16))
assert float(np.asarray(k(np.zeros(16)))[0]) == 2.0
jaxcache.wait_for_stored_kernels()
print("bad", bad)
"""


def case_two_runs_one_cache(tmp, shared, capsys):
    import os
    import subprocess
    import sys
    env = dict(os.environ, HILENS_GRID_CACHE_DIR=str(tmp / "grids"), HILENS_JAX_CACHE_DIR=str(tmp / "jax"),
               HILENS_GRID_CACHE="1", JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-c", _STORE_SCRIPT, str(k)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for k in range(2)]
    outs = [p.communicate(timeout=180) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
        assert out.strip().endswith("bad 0"), out          # never a half-written or mixed grid read back
    assert not [f for f in (tmp / "grids").iterdir() if f.suffix != ".npz"]     # no temporary file left
    from hilens_infer.jaxcache import unpack_executable
    for f in (tmp / "jax" / "executables").glob("two-runs-*.bin"):
        assert unpack_executable(f.read_bytes()) is not None


def _fake_chunk(tmp, name, chash):
    import jax

    from hilens_infer.simset import synthetic_simset
    from hilens_infer.simulate.files import write_chunk
    ds = synthetic_simset(hrandom.key(9), 10, seed=9)
    ds.attrs.update({"config_hash": chash, "chunk": 0, "source": "b"})
    return write_chunk(ds, tmp / name)


def case_out_other_source(tmp, shared, capsys):
    from hilens_infer.simulate import SimulationConfig, simulate_to_dir
    from hilens_infer.simulate.files import chunk_path
    src = tmp / "b.toml"
    src.write_text("name = 'b'\nz = 1.0\n[position]\nra_deg = 39.97\ndec_deg = -1.58\n")
    spec = "sis:theta_e=10,ra=39.97134,dec=-1.58226,z=0.375"
    cfg = SimulationConfig(n=8, chunk=8, prior="uniform:8,8.5", seed=0)
    out = tmp / "out"
    out.mkdir()
    # another source also named 'b' (another position, so another configuration) already wrote this folder
    p = chunk_path(out, "b", spec, 0)
    _fake_chunk(out, p.name, "0123456789abcdef")
    _raises(InputError, r"b__.*__c0000.nc exists: pass --resume", lambda: simulate_to_dir(src, spec, cfg, out))
    _raises(InputError, r"b__.*__c0000.nc was written by a different configuration .*use another output folder",
            lambda: simulate_to_dir(src, spec, cfg, out, resume=True))
    # and the CLI: exit 2, nothing traced, the other run's file untouched
    before = p.read_bytes()
    _cli_exit_err(["simulate", str(src), "--lens", spec, "--n", "8", "--chunk", "8", "--prior", "uniform:8,8.5",
                   "--out", str(out), "--resume"], r"written by a different configuration", capsys, code=2)
    assert p.read_bytes() == before


def case_interrupted_writes(tmp, shared, capsys):
    """Ctrl-C while a chunk, a posterior, an emulator or a population table is being written: the final name
    never holds half a file, no temporary file is left, and the next run finds nothing to read back."""
    import arviz as az
    import jax
    import xarray as xr

    from hilens_infer.infer import save_posterior
    from hilens_infer.population.simulate import gaussian_emulator
    from hilens_infer.population import read_population_table, write_population_table
    from hilens_infer.simset import open_simsets, synthetic_simset
    from hilens_infer.simulate.files import chunk_is_valid, write_chunk

    def interrupting(real):
        def half(self, path, *a, **k):                    # half a file on disk, then the Ctrl-C
            Path(path).write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
            raise KeyboardInterrupt
        return half

    d = tmp / "sims"
    ds = synthetic_simset(hrandom.key(3), 20, seed=3)
    orig = xr.Dataset.to_netcdf
    xr.Dataset.to_netcdf = interrupting(orig)
    try:
        with pytest.raises(KeyboardInterrupt):
            write_chunk(ds, d / "s__t__c0000.nc")
    finally:
        xr.Dataset.to_netcdf = orig
    assert list(d.iterdir()) == [] and not chunk_is_valid(d / "s__t__c0000.nc")
    _raises(FileFormatError, r"folder holds no SimulationSet chunk files", lambda: open_simsets(d))
    write_chunk(ds, d / "s__t__c0000.nc")                    # running again: a whole chunk
    assert open_simsets(d).sizes["draw"] == 20

    idata = az.from_dict(posterior={"alpha": np.zeros((1, 5))})
    orig_i = az.InferenceData.to_netcdf
    az.InferenceData.to_netcdf = interrupting(orig_i)
    try:
        with pytest.raises(KeyboardInterrupt):
            save_posterior(idata, tmp / "fit" / "pop.nc")
    finally:
        az.InferenceData.to_netcdf = orig_i
    assert list((tmp / "fit").iterdir()) == []

    e = gaussian_emulator(0.6, 0.2, z_source=1.0, name="g")
    e.save(tmp / "emu.json")
    s = read_population_table(_pop_table(tmp))
    good = (tmp / "table.csv").read_bytes()
    real_write = Path.write_text

    def write_then_ctrl_c(self, data, *a, **k):
        if self.name.endswith(".tmp"):
            real_write(self, data[:11], *a, **k)
            raise KeyboardInterrupt
        return real_write(self, data, *a, **k)
    Path.write_text = write_then_ctrl_c
    try:
        for fn in (lambda: write_population_table(s, tmp / "table.csv"), lambda: e.save(tmp / "emu.json")):
            with pytest.raises(KeyboardInterrupt):
                fn()
    finally:
        Path.write_text = real_write
    assert (tmp / "table.csv").read_bytes() == good            # the old table, whole
    assert read_population_table(tmp / "table.csv").names == s.names
    from hilens_infer.emulator import load_emulator
    assert load_emulator(tmp / "emu.json").to_dict() == e.to_dict()    # the old emulator, whole
    assert not list(tmp.glob(".*.tmp"))


CASES = [
    Case("hff-analytic", "an analytic lens as an HFF pair: SIS, point mass, NFW, cored or not, 500-3000 px, "
         "float32/64, Dec 0-89 (6000 px in a slow test)",
         "works: median curl / median grad alpha <= 2.1e-5, 100x below the threshold 0.01; their swapped or "
         "sign-flipped pairs >= 0.33 are refused (was: singular SIS refused, rms(curl)/rms(div) 0.058-0.094)",
         case_hff_analytic),
    Case("hff-real-margin", "Williams v4 maps of the three clusters as given, swapped, one sign flipped",
         "accepted (3e-6) / refused (>= 0.33), each >= 10x from the threshold", case_hff_real_swapped_margin,
         data=True),
    Case("pop-duplicate", "`population fit` with one row repeated, or two rows with one source id",
         "FileFormatError naming the line and the first line of that source (was: fitted as more sources, "
         "alpha 9.607 for 9.523)", case_pop_duplicate),
    Case("pop-z-mismatch", "`population fit`, every row z = 0.5, emulators fitted at z_source = 1.0",
         "FileFormatError with line: z differs from the emulators' z_source, as `reconstruct` says "
         "(was: alpha 8.819 for 9.523)", case_pop_z_mismatch),
    Case("pop-negative-limit", "`population fit` with an upper-limit row whose limit is negative",
         "FileFormatError with line: the limit must be > 0 (a forced flux may be negative) (was: a fit)",
         case_pop_negative_limit),
    Case("table-bom", "population table saved with a UTF-8 byte-order mark, or as UTF-16",
         "works: the same sample (was: unknown column '\\ufeffsource'; a traceback)", case_table_bom),
    Case("emulators-simset", "a SimulationSet `.nc` given to `reconstruct --emulators`",
         "FileFormatError: this is a netCDF-4/HDF5 file, not an emulator JSON file (was: UnicodeDecodeError "
         "traceback)", case_emulators_simset),
    Case("emulator-shapes", "`Emulator(...)` built from arrays of the wrong shapes",
         "InputError when built, naming the shapes (was: 'z_source must be a finite number, got nan' later)",
         case_emulator_shapes),
    Case("images-two-z", "`lens check-images`: one system's images at two redshifts (either line order)",
         "FileFormatError naming the system, both images, lines and redshifts (was: the first line's z, chi2_pos "
         "48.94 or 1309.11)", case_images_two_z, data=True),
    Case("images-ra-hours", "`lens check-images`: an image whose RA is written in hours",
         "FileFormatError naming the image, its line and the RA in degrees it would have (was: 'not found, "
         "counted 0', chi2_pos 48.94 -> 46.55)", case_images_ra_hours, data=True),
    Case("chi2-no-sigma", "`lens check-images --json` on a model whose positional errors are unknown",
         "chi2_pos null with `chi2_pos_note` saying why and which option gives it (was: null, no reason)",
         case_chi2_pos_no_sigma, data=True),
    Case("lens-info-hff", "`hilens lens info X.fits,Y.fits`",
         "error: an HFF map pair, not a Lenstool model (was: '--z-lens is required', an option lens info lacks)",
         case_lens_info_hff),
    Case("emulate-duplicate", "`hilens emulate` given the same chunks twice (a repeated glob), or a renamed copy",
         "each chunk read once, with a DuplicateChunkWarning naming the copies (was: the draws counted twice); a "
         "copy in a subfolder is still not read", case_emulate_duplicate_chunks),
    Case("reconstruct-one-chain", "`reconstruct --chains 1` (Python `num_chains=1`)",
         "works; r_hat reported as n/a for one chain (was: ValueError: not enough values to unpack, in "
         "infer/model.py); end to end in a slow test", case_reconstruct_one_chain),
    Case("options-at-parse", "`population simulate --relation 9.4,0.6,nan` or `--draws 200`, `systematics --n 200`, "
         "`population forecast --repeats 0` or `--relation ...,nan`",
         "exit 2 while the arguments are parsed, naming the option and the bound (375 draws: 300 fitted + 20 % "
         "held out); the Python API names its argument before any work (was: a failure after minutes of tracing, "
         "or internal argument names)", case_options_at_parse),
    Case("env-cache-mb", "`HILENS_GRID_CACHE_MB=abc` or `-1`",
         "InputError naming the variable, before any work, warm or empty cache (was: ignored on a warm cache, a "
         "failure after the tracing on an empty one)", case_env_cache_mb),
    Case("magnify-messages", "`hilens magnify --pixel 5`, `--z 1e4`, `--log-mhi 2`",
         "exit 2 naming the option and its range (was: 'coarse_pixel_arcsec must lie in [5, inf]', a message about "
         "--search-half-size)", case_magnify_messages),
    Case("magnifier-api", "`Magnifier(..., ra_deg=nan)`, `dec_deg=95`, `z=1e4`, `Magnifier.mu(2.0)`",
         "InputError naming ra_deg / dec_deg / z / log_mhi and the range, before any grid (was: 'centre_arcsec "
         "... got None', a bare ValueError, an 84 GiB allocation)", case_magnifier_api),
    Case("kernel-bitflip", "a stored compiled kernel (`<cache>/executables/*.bin`) with one bit flipped in its "
         "machine code", "the file's SHA-256 is checked before it is deserialized: deleted and compiled again, the "
         "run and later runs work (was: LLVM ERROR, exit 134, every later run too)", case_kernel_bitflip),
    Case("two-runs-one-cache", "two runs writing one grid store and one compiled-kernel folder at once",
         "each reads back only whole files (its own or the other's), no temporary file is left", case_two_runs_one_cache),
    Case("out-other-source", "`hilens simulate --out DIR` (with or without `--resume`) where DIR holds another "
         "source's chunks under the same name", "InputError / exit 2 before any tracing: the file exists, or was "
         "written by a different configuration; the other run's files are never touched or mixed in",
         case_out_other_source),
    Case("ctrl-c", "Ctrl-C while `simulate` writes a chunk or `population fit` its posterior (also an emulator, a "
         "population table), then running again", "nothing half-written under the final name, no temporary file "
         "left; the next run reads only whole files (table and emulator JSON now written atomically too)",
         case_interrupted_writes),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_2(case, tmp_path, capsys, request):
    shared = request.getfixturevalue("shared_data") if case.data else None
    case.run(tmp_path, shared, capsys)


# ---- population table: property-based (like tests/test_readers_property.py) -------------------
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FAST = settings(max_examples=60, deadline=None, database=None, phases=[Phase.explicit, Phase.generate],
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
_ROWS = [f"S{j},emu.json,{0.1 * j - 0.2:.3f},0.1{j},{'true' if j == 4 else 'false'},{9.6 + 0.1 * j:.2f},0.1,"
         f"{3 + j}.5,0.4,1.0" for j in range(6)]
_NUMERIC = ("flux_jyhz", "sigma_jyhz", "log_mstar_im", "err_log_mstar_im", "mu_im", "err_mu_im", "z")


@pytest.fixture(scope="module")
def pop_table(tmp_path_factory):
    d = tmp_path_factory.mktemp("poptable")
    from hilens_infer.population import read_population_table
    p = _pop_table(d, list(_ROWS))
    return d, p.read_text(), read_population_table(p)


def _same(a, b, rows=None) -> bool:
    idx = list(range(b.n)) if rows is None else rows
    sub = b.subset(np.asarray(idx, int))
    return (a.names == sub.names and all(np.array_equal(getattr(a, k), getattr(sub, k)) for k in _NUMERIC)
            and np.array_equal(a.upper_limit, sub.upper_limit))


def _outcome(d, text, name="t.csv", encoding="utf-8"):
    from hilens_infer.population import read_population_table
    p = d / name
    p.write_bytes(text.encode(encoding))
    try:
        return read_population_table(p)
    except FileFormatError as exc:
        assert p.name in str(exc), exc                 # the error names the file
        return exc


@FAST
@given(st.data())
def test_pop_table_row_deleted_is_that_source_less(pop_table, data):
    d, text, ref = pop_table
    lines = text.splitlines()
    k = data.draw(st.integers(0, len(lines) - 1))
    out = _outcome(d, "\n".join(lines[:k] + lines[k + 1:]) + "\n")
    if k == 0:
        assert isinstance(out, FileFormatError)         # no header: an error
    else:
        assert not isinstance(out, Exception), out
        assert _same(out, ref, [j for j in range(ref.n) if j != k - 1])


@FAST
@given(st.data())
def test_pop_table_cut_is_an_error_or_a_prefix(pop_table, data):
    d, text, ref = pop_table
    cut = data.draw(st.integers(0, len(text) - 1))
    out = _outcome(d, text[:cut])
    if isinstance(out, Exception):
        return
    # whole rows kept: the first rows, with the same values (a cut inside the last 'z = 1.0' is '1.' or '1')
    assert _same(out, ref, list(range(out.n)))


@FAST
@given(st.data(), st.sampled_from(["nan", "inf", "-inf", "1e999", "x", "", "0x1p3", "1,0"]))
def test_pop_table_junk_value_is_an_error(pop_table, data, junk):
    d, text, ref = pop_table
    lines = text.splitlines()
    header = lines[0].split(",")
    r = data.draw(st.integers(1, len(lines) - 1))
    c = data.draw(st.sampled_from([header.index(k) for k in _NUMERIC + ("upper_limit", "emulators")]))
    f = lines[r].split(",")
    f[c] = junk
    lines[r] = ",".join(f)
    assert isinstance(_outcome(d, "\n".join(lines) + "\n"), FileFormatError)


@FAST
@given(st.data())
def test_pop_table_misspelt_column_or_repeated_row_is_an_error(pop_table, data):
    d, text, ref = pop_table
    lines = text.splitlines()
    header = lines[0].split(",")
    c = data.draw(st.integers(0, len(header) - 1))
    name = header[c]
    i = data.draw(st.integers(0, len(name) - 1))
    header[c] = name[:i] + name[i + 1:]                   # one letter dropped
    assert isinstance(_outcome(d, "\n".join([",".join(header)] + lines[1:]) + "\n"), FileFormatError)
    r = data.draw(st.integers(1, len(lines) - 1))
    at = data.draw(st.integers(1, len(lines)))
    dup = lines[:at] + [lines[r]] + lines[at:]
    assert isinstance(_outcome(d, "\n".join(dup) + "\n"), FileFormatError)


@FAST
@given(st.sampled_from(["utf-8", "utf-8-sig", "utf-16", "utf-16-le", "utf-16-be"]),
       st.sampled_from(["\n", "\r\n"]))
def test_pop_table_encodings_and_line_ends_read_the_same(pop_table, encoding, eol):
    d, text, ref = pop_table
    body = eol.join(text.splitlines()) + eol
    if encoding in ("utf-16-le", "utf-16-be"):            # with the byte-order mark a UTF-16 editor writes
        body = "\ufeff" + body
    out = _outcome(d, body, encoding=encoding)
    assert not isinstance(out, Exception), out
    assert _same(out, ref)
