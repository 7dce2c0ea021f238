"""Disk cache of evaluated deflection grids (``hilens_infer.lens.cache``) and model fingerprints."""
from __future__ import annotations

import os

import numpy as np
import pytest

import jax.numpy as jnp

from hilens_infer import random as hrandom
from hilens_infer.errors import InputError
from hilens_infer.lens.cache import (cached_deflection_grid, evaluate_deflection_grid, grid_cache_key,
                                     model_fingerprint, model_hash)
from hilens_infer.lens.deflection_map import DeflectionMapLens
from hilens_infer.lens.lenstool import load_lens_model
from hilens_infer.lens.parametric import parse_lens_spec
from hilens_infer.settings import cache_root

SPEC = "sie:theta_e=15,q=0.8,pa=20,core=1.5,ra=39.97134,dec=-1.58226,z=0.375+shear:gamma=0.03,pa=10"
X = np.linspace(-20.0, 20.0, 41)
Y = np.linspace(-15.0, 15.0, 31)


class _Counting:
    """Counts calls of a model's evaluation method (instance attribute shadows the class method)."""

    def __init__(self, model, method="deflection_arcsec"):
        self.n = 0
        orig = getattr(model, method)

        def counted(*a, **k):
            self.n += 1
            return orig(*a, **k)

        setattr(model, method, counted)


def test_second_call_is_served_from_disk(tmp_path):
    lens = parse_lens_spec(SPEC)
    calls = _Counting(lens)
    ax1, ay1, info1 = cached_deflection_grid(lens, X, Y, cache_dir=tmp_path, return_info=True, chunk_points=500)
    assert not info1["hit"] and info1["stored"] and calls.n == 3          # 1271 points in chunks of 500
    assert info1["path"].parent == tmp_path and info1["path"].name == info1["key"] + ".npz"
    ax2, ay2, info2 = cached_deflection_grid(lens, X, Y, cache_dir=tmp_path, return_info=True)
    assert info2["hit"] and calls.n == 3                                    # no evaluation
    assert np.array_equal(ax1, ax2) and np.array_equal(ay1, ay2)
    assert info2["seconds"] < info1["seconds"]
    # the values are the model's, row j = y[j], column i = x[i]
    gx, gy = np.meshgrid(X, Y)
    ex, ey = lens.deflection_arcsec(jnp.asarray(gx), jnp.asarray(gy))
    assert ax1.shape == (31, 41) and np.max(np.abs(ax1 - np.asarray(ex))) < 1e-12
    assert np.max(np.abs(ay1 - np.asarray(ey))) < 1e-12
    # no temporary files left behind
    assert [p.name for p in tmp_path.iterdir()] == [info1["path"].name]


def test_key_changes_with_parameters_grid_and_is_stable(tmp_path):
    a = parse_lens_spec(SPEC)
    b = parse_lens_spec(SPEC)
    assert model_hash(a) == model_hash(b)                                    # same numbers, same key
    assert model_hash(parse_lens_spec(SPEC, name="another name")) == model_hash(a)
    k0 = grid_cache_key(a, X, Y)
    assert k0 == grid_cache_key(b, X.copy(), Y.copy())
    c = parse_lens_spec(SPEC.replace("theta_e=15", "theta_e=15.000001"))
    assert model_hash(c) != model_hash(a) and grid_cache_key(c, X, Y) != k0
    d = parse_lens_spec(SPEC.replace("ra=39.97134", "ra=39.97135"))     # frame
    assert grid_cache_key(d, X, Y) != k0
    assert grid_cache_key(a, X + 1e-9, Y) != k0                              # grid
    assert grid_cache_key(a, X[:-1], Y) != k0
    # a changed parameter is evaluated again, not served from the other model's file
    cached_deflection_grid(a, X, Y, cache_dir=tmp_path)
    calls = _Counting(c)
    _, _, info = cached_deflection_grid(c, X, Y, cache_dir=tmp_path, return_info=True)
    assert not info["hit"] and calls.n == 1


def test_corrupt_or_mismatching_file_is_recomputed(tmp_path):
    lens = parse_lens_spec(SPEC)
    ax0, ay0, info = cached_deflection_grid(lens, X, Y, cache_dir=tmp_path, return_info=True)
    path = info["path"]
    for damage in ("truncate", "garbage", "other-key", "nan"):
        if damage == "truncate":
            data = path.read_bytes()
            path.write_bytes(data[: len(data) // 2])
        elif damage == "garbage":
            path.write_bytes(b"not an npz file at all")
        elif damage == "other-key":                 # a valid file with another key under this name
            np.savez(path, ax=ax0 + 1, ay=ay0, x=X, y=Y, key=np.str_("0" * 64), description=np.str_("{}"))
        else:                                       # right key, but non-finite values
            bad = ax0.copy()
            bad[3, 4] = np.nan
            np.savez(path, ax=bad, ay=ay0, x=X, y=Y, key=np.str_(info["key"]), description=np.str_("{}"))
        calls = _Counting(lens)
        ax, ay, inf2 = cached_deflection_grid(lens, X, Y, cache_dir=tmp_path, return_info=True)
        assert not inf2["hit"] and calls.n == 1, damage
        assert np.array_equal(ax, ax0) and np.array_equal(ay, ay0)
        # ... and the rewritten file is good again
        calls = _Counting(lens)
        _, _, inf3 = cached_deflection_grid(lens, X, Y, cache_dir=tmp_path, return_info=True)
        assert inf3["hit"] and calls.n == 0


def test_cache_dir_from_environment_and_unwritable_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("HILENS_CACHE", str(tmp_path / "envcache"))
    assert cache_root() == tmp_path / "envcache"
    lens = parse_lens_spec(SPEC)
    _, _, info = cached_deflection_grid(lens, X[:5], Y[:4], return_info=True)
    assert info["path"].parent == tmp_path / "envcache" and info["path"].exists()
    monkeypatch.delenv("HILENS_CACHE")
    assert cache_root() == __import__("pathlib").Path.home() / ".cache" / "hilens"
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.warns(UserWarning, match="could not write"):
        ax, _, info = cached_deflection_grid(lens, X[:5], Y[:4], cache_dir=blocker / "sub", return_info=True)
    assert not info["stored"] and ax.shape == (4, 5)


def test_argument_errors_and_uncacheable_models():
    lens = parse_lens_spec(SPEC)
    with pytest.raises(InputError, match="x_arcsec_1d"):
        cached_deflection_grid(lens, np.zeros((2, 2)), Y)
    with pytest.raises(InputError, match="finite"):
        cached_deflection_grid(lens, X, np.array([0.0, np.nan]))

    class Anonymous:
        name = "anon"

    with pytest.raises(InputError, match="no fingerprint"):
        model_fingerprint(Anonymous())


def test_deflection_map_lens_is_keyed_by_its_arrays(tmp_path):
    lens = parse_lens_spec(SPEC)
    wcs = lens.frame.grid_wcs(21, 21, 1.0)
    gx = -(np.arange(21) - 10.0)
    gy = np.arange(21) - 10.0
    GX, GY = np.meshgrid(gx, gy)
    ae, an = (np.asarray(v) for v in lens.deflection_arcsec(jnp.asarray(GX), jnp.asarray(GY)))
    m1 = DeflectionMapLens.from_arrays(-ae, an, wcs, 0.375)
    m2 = DeflectionMapLens.from_arrays(-ae * (1 + 1e-12), an, wcs, 0.375)
    assert model_hash(m1) != model_hash(m2)
    assert model_hash(m1) == model_hash(DeflectionMapLens.from_arrays(-ae, an, wcs, 0.375))
    ax, ay = cached_deflection_grid(m1, np.linspace(-5, 5, 11), np.linspace(-5, 5, 11), cache_dir=tmp_path)
    assert np.max(np.abs(ax - np.asarray(lens.deflection_arcsec(*np.meshgrid(np.linspace(-5, 5, 11),
                                                                              np.linspace(-5, 5, 11)))[0]))) < 0.5


@pytest.fixture(scope="module")
def a370(shared_data):
    return load_lens_model(str(shared_data / "hff_lenstool/abell370/cats_v4/best.par"))


def test_lenstool_fingerprints_and_two_plane_cache(a370, tmp_path):
    # realisations differ from the best model and from each other; a copy does not
    r0, r1 = a370.realisation(0), a370.realisation(1)
    hashes = {model_hash(a370), model_hash(r0), model_hash(r1)}
    assert len(hashes) == 3
    assert model_hash(a370.copy(name="renamed")) == model_hash(a370)
    fp = model_fingerprint(a370)
    assert fp["z_planes"] == [0.375, 1.05] and fp["frame"] == [39.97134, -1.58226]
    assert fp["cosmology"]["H0"]["value"] == 70.0 and len(fp["planes"][1]) == 30
    # two planes: z_source is required and part of the key
    with pytest.raises(InputError, match="several lens planes.*z_source"):
        cached_deflection_grid(a370, X[:6], Y[:5], cache_dir=tmp_path)
    k2 = grid_cache_key(a370, X, Y, z_source=2.0)
    assert k2 != grid_cache_key(a370, X, Y, z_source=3.0)
    from hilens_infer.cosmology import Cosmology

    assert k2 != grid_cache_key(a370, X, Y, z_source=2.0, cosmology=Cosmology.planck15())
    calls = _Counting(a370, "effective_deflection_arcsec")
    ax, ay, info = cached_deflection_grid(a370, X, Y, cache_dir=tmp_path, z_source=2.0, return_info=True)
    assert not info["hit"] and calls.n == 1 and info["key"] == k2
    _, _, info = cached_deflection_grid(a370, X, Y, cache_dir=tmp_path, z_source=2.0, return_info=True)
    assert info["hit"] and calls.n == 1
    gx, gy = np.meshgrid(X, Y)
    bx, by = (np.asarray(v) for v in a370.source_positions(jnp.asarray(gx), jnp.asarray(gy), 2.0))
    eff = float(a370.cosmology.lens_efficiency(a370.z_lens, 2.0))
    assert np.max(np.abs(gx - eff * ax - bx)) < 1e-10 and np.max(np.abs(gy - eff * ay - by)) < 1e-10
    # a single plane ignores z_source (its D_LS/D_S = 1 map does not depend on it)
    plane = a370.planes[0]
    assert grid_cache_key(plane, X, Y) == grid_cache_key(plane, X, Y, z_source=2.0)
    a1, _ = evaluate_deflection_grid(plane, X[:4], Y[:3])
    assert a1.shape == (3, 4)


def test_cache_files_are_written_atomically(tmp_path, monkeypatch):
    """A crash while writing leaves no file under the final name (temporary + os.replace)."""
    lens = parse_lens_spec(SPEC)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.warns(UserWarning, match="disk full"):
        _, _, info = cached_deflection_grid(lens, X[:5], Y[:4], cache_dir=tmp_path, return_info=True)
    assert not info["stored"] and not info["path"].exists()
    assert list(tmp_path.iterdir()) == []                                   # temporary removed


# ---------------------------------------------------------------------------------------------
# the fast Lenstool evaluation path the cached grids come from (lens/lenstool.py)
# ---------------------------------------------------------------------------------------------
def test_vectorised_log_ratio_and_atan2_are_exact_to_a_few_ulp():
    import jax

    from hilens_infer.lens.profiles import atan2_vec as _atan2_vec, log_ratio as _log_ratio

    rng = hrandom.rng(5)
    u, v = rng.uniform(-340, 340, (2, 20000))
    keep = np.abs(u - v) > 1                       # reference ln(a/b): one rounding of a/b, |ln| > 1
    a = np.concatenate([np.exp(u[keep]), 1 + rng.uniform(-1e-6, 1e-6, 5000)])
    b = np.concatenate([np.exp(v[keep]), np.ones(5000)])
    got = np.asarray(jax.jit(_log_ratio)(jnp.asarray(a), jnp.asarray(b)))
    want = np.log(a / b)
    want[-5000:] = np.log1p(a[-5000:] - 1.0)        # exact reference near 1 (a - 1 is exact there)
    assert np.max(np.abs(got - want) / np.spacing(np.abs(want))) <= 4
    # special values as jnp.log(a / b) under jit (XLA's CPU backend flushes subnormals to zero)
    sa = jnp.array([0.0, 1.0, 0.0, np.inf, 2.0, np.nan, 5e-320, 1.0, np.inf])
    sb = jnp.array([1.0, 0.0, 0.0, 1.0, np.inf, 1.0, 1.0, 3e-310, np.inf])
    sp = np.asarray(jax.jit(_log_ratio)(sa, sb))
    ref = np.asarray(jax.jit(lambda u, v: jnp.log(u / v))(sa, sb))
    assert np.array_equal(sp, ref, equal_nan=True), (sp, ref)
    g = jax.grad(lambda u, v: _log_ratio(u, v), argnums=(0, 1))(2.0, 5.0)
    assert abs(g[0] - 0.5) < 1e-15 and abs(g[1] + 0.2) < 1e-15
    y, x = rng.normal(size=(2, 20000)) * np.exp(rng.uniform(-20, 20, (2, 20000)))
    t = np.asarray(_atan2_vec(jnp.asarray(y), jnp.asarray(x)))
    assert np.max(np.abs(t - np.arctan2(y, x))) < 1e-15 and float(_atan2_vec(0.0, 0.0)) == 0.0


@pytest.mark.parametrize("folder", ["abell2744/cats",
                                    pytest.param("abells1063/cats_gold", marks=pytest.mark.slow)])  # + shear
def test_fast_plane_evaluation_equals_the_profile_kernels(shared_data, folder):
    import jax

    from hilens_infer.lens import profiles as P
    from hilens_infer.lens.lenstool import read_lenstool

    plane = read_lenstool(shared_data / "hff_lenstool" / folder / "best.par").planes[0]
    c = plane._consts
    rng = hrandom.rng(7)
    xs = np.array([p.x_arcsec for p in plane.potentials])
    ys = np.array([p.y_arcsec for p in plane.potentials])
    x = np.concatenate([rng.uniform(-90, 90, 1000), xs, xs + 1e-3, xs + 0.05])   # centres and near them
    y = np.concatenate([rng.uniform(-90, 90, 1000), ys, ys, ys - 0.03])

    def reference(xx, yy):
        gx, gy = P.dpie_deflection_prepared(xx[None], yy[None], P.dpie_prepare(*[jnp.asarray(v)[:, None]
                                                                               for v in c["ell"]]))
        ax, ay = gx.sum(0), gy.sum(0)
        if "cir" in c:
            hx, hy = P.dpie_deflection_circular(xx[None], yy[None], *[jnp.asarray(v)[:, None] for v in c["cir"]])
            ax, ay = ax + hx.sum(0), ay + hy.sum(0)
        if "shear" in c:
            hx, hy = P.shear_deflection(xx[None], yy[None], *c["shear"])
            ax, ay = ax + hx.sum(0), ay + hy.sum(0)
        return ax, ay

    got = np.asarray(plane.deflection_lt(x, y))
    want = np.asarray(jax.jit(reference)(jnp.asarray(x), jnp.asarray(y)))
    rel = np.hypot(*(got - want)) / np.hypot(*want)
    assert np.max(rel) < 1e-12
    pts = jnp.asarray(np.stack([x[:64], y[:64]], axis=1))
    jn = jax.jit(jax.vmap(jax.jacfwd(lambda v: jnp.stack(plane.deflection_lt(v[0], v[1])))))(pts)
    jo = jax.jit(jax.vmap(jax.jacfwd(lambda v: jnp.stack([a[0] for a in reference(v[0][None], v[1][None])]))))(pts)
    assert float(jnp.max(jnp.abs(jn - jo)) / jnp.max(jnp.abs(jo))) < 1e-12
