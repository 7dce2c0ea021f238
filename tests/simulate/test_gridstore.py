"""The disk store of traced level grids (simulate/gridstore.py): a grid read back gives the same magnifications
bit for bit, a damaged or foreign file is traced again, the key follows the lens's numbers, the store can be
turned off, and the folder is kept under its cap."""
import json

import numpy as np
import pytest

from hilens_infer.cosmology import PLANCK15
from hilens_infer.lens.parametric import parse_lens_spec
from hilens_infer.raytrace import GridSettings
from hilens_infer.simulate import draw_parameters, gridstore
from hilens_infer.simulate import grids as G
from hilens_infer.simulate.priors import MassPrior

SPEC = "sis:theta_e=20,ra=39.97134,dec=-1.58226,z=0.375"
FAST = GridSettings(pixel_arcsec=0.4, search_half_size_arcsec=50, min_pixels_per_rd=0.5)
CENTRE = (0.0, 30.0)  # 30" North of the SIS: one image per level grid


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("HILENS_GRID_CACHE_DIR", str(tmp_path / "grids"))
    monkeypatch.delenv("HILENS_GRID_CACHE", raising=False)
    monkeypatch.delenv("HILENS_GRID_CACHE_MB", raising=False)
    G._GRID_CACHE.clear()
    yield tmp_path / "grids"
    G._GRID_CACHE.clear()


def _run(lens, draws, cache_key="store-test"):
    t = {}
    G._GRID_CACHE.clear()  # a fresh process: nothing in memory
    out = G.magnify_draws(lens, 1.0, CENTRE, draws, FAST, PLANCK15, cache_key=cache_key, timings=t,
                          log_mhi_range=(8.0, 9.5))
    return out["mu"], t


def _draws(n=40, seed=3):
    return draw_parameters(seed, n, MassPrior.parse("uniform:8,9.5"))


def test_a_stored_grid_gives_the_same_magnifications_bit_for_bit(store):
    lens = parse_lens_spec(SPEC)
    d = _draws()
    mu1, t1 = _run(lens, d)
    files = sorted(store.glob("*.npz"))
    assert t1.get("n_grids", 0) == len(files) >= 1 and t1.get("n_grids_read", 0) == 0
    mu2, t2 = _run(lens, d, cache_key="another-process")  # in-memory keys differ; the disk key is the content
    assert t2.get("n_grids", 0) == 0 and t2["n_grids_read"] == len(files)
    assert np.array_equal(mu1, mu2)
    # a point-like SIS image far from the caustic: mu of a disk is close to the point value 1 + theta_E / beta
    assert np.all(np.abs(mu1 / (1 + 20.0 * float(lens.linear_efficiency(1.0, PLANCK15)) / 30.0) - 1) < 0.02)


def test_damaged_or_foreign_files_are_traced_again(store):
    lens = parse_lens_spec(SPEC)
    d = _draws()
    mu1, _ = _run(lens, d)
    files = sorted(store.glob("*.npz"))
    files[0].write_bytes(files[0].read_bytes()[:1000])  # truncated
    if len(files) > 2:  # a file under another grid's name: its stored key and description do not match
        files[1].write_bytes(files[2].read_bytes())
    mu2, t2 = _run(lens, d)
    assert t2.get("n_grids", 0) >= 1  # traced again, not trusted
    assert np.array_equal(mu1, mu2)
    mu3, t3 = _run(lens, d)  # and rewritten: every grid reads back now
    assert t3.get("n_grids", 0) == 0 and np.array_equal(mu1, mu3)


def test_the_key_follows_the_lens_numbers_and_settings(store):
    d = _draws()
    _run(parse_lens_spec(SPEC), d)
    n0 = len(list(store.glob("*.npz")))
    _, t = _run(parse_lens_spec(SPEC.replace("theta_e=20", "theta_e=20.001")), d)
    assert t.get("n_grids_read", 0) == 0 and len(list(store.glob("*.npz"))) == 2 * n0
    k1 = gridstore.store_key(parse_lens_spec(SPEC), 1.0, CENTRE, 5.0, FAST, PLANCK15)[0]
    assert k1 == gridstore.store_key(parse_lens_spec(SPEC), 1.0, CENTRE, 5.0, FAST, PLANCK15)[0]
    assert k1 != gridstore.store_key(parse_lens_spec(SPEC), 1.0, CENTRE, 5.0 + 1e-12, FAST, PLANCK15)[0]
    assert k1 != gridstore.store_key(parse_lens_spec(SPEC), 1.0, CENTRE, 5.0,
                                     GridSettings(pixel_arcsec=0.4, search_half_size_arcsec=50), PLANCK15)[0]
    meta = json.loads(str(np.load(next(store.glob("*.npz")))["meta"]))
    assert meta["description"]["builder"] == gridstore.BUILDER_VERSION


def test_off_and_cap(store, monkeypatch):
    lens = parse_lens_spec(SPEC)
    d = _draws()
    monkeypatch.setenv("HILENS_GRID_CACHE", "0")
    _run(lens, d)
    assert not store.exists() and gridstore.store_key(lens, 1.0, CENTRE, 5.0, FAST, PLANCK15) is None
    monkeypatch.delenv("HILENS_GRID_CACHE")
    _run(lens, d)
    files = sorted(store.glob("*.npz"), key=lambda p: p.stat().st_mtime)
    sizes = [p.stat().st_size for p in files]
    # a cap just below the total: the least recently used file goes, the rest stay
    removed = gridstore.trim(store, cap_bytes=sum(sizes) - 1)
    assert removed == sizes[0] and not files[0].exists() and all(p.exists() for p in files[1:])
    monkeypatch.setenv("HILENS_GRID_CACHE_MB", "lots")
    with pytest.raises(Exception, match="HILENS_GRID_CACHE_MB"):
        gridstore.trim(store)


def test_cache_command_reports_and_clears_the_store(store, capsys):
    from hilens_infer.cli import main

    _run(parse_lens_spec(SPEC), _draws())
    n = len(list(store.glob("*.npz")))
    assert main(["cache", "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)["level_grids"]
    assert rec["dir"] == str(store) and rec["files"] == n and rec["bytes"] == sum(p.stat().st_size
                                                                                  for p in store.glob("*.npz"))
    assert main(["cache", "clear", "--grids"]) == 0
    assert not (store.exists() and list(store.glob("*.npz")))
    assert "cleared level_grids" in capsys.readouterr().out
