"""Property-based tests of every reader (issue "Nothing silently wrong"): random truncations, deletions and
perturbations of real inputs give either an error that names the file, or the same model / result as the intact
input, or (for a deleted line that sets one documented, defaulted parameter) a result that differs in that one
place only. No other outcome: never a different number from a damaged file without a word.

Inputs: the shared CATS S1063 gold ``best.par`` and Williams A370 HFF maps (``../shared/data``), the repository's
source TOML files, a SimulationSet chunk and an emulator JSON written by the package itself.
"""
from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from astropy.io import fits
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from hilens_infer import random as hrandom
from hilens_infer.emulator import fit_emulator, load_emulator
from hilens_infer.errors import FileFormatError, HilensError
from hilens_infer.lens.deflection_map import read_hff_maps
from hilens_infer.lens.lenstool import read_par
from hilens_infer.lens.lenstool.model import model_from_par
from hilens_infer.paths import BUILTIN_SOURCES
from hilens_infer.simset import CHECKSUM_ATTR, open_simsets, synthetic_simset
from hilens_infer.simulate.files import write_chunk
from hilens_infer.sources import read_source

pytestmark = pytest.mark.data
# no shrinking (a failure prints its draws; shrinking a 3700-line file costs minutes) and no example database
FAST = settings(max_examples=100, deadline=None, database=None, phases=[Phase.explicit, Phase.generate],
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _names_file(exc: Exception, path) -> bool:
    return Path(str(path)).name in str(exc)


# ---------------------------------------------------------------------------------------------
# Lenstool best.par
# ---------------------------------------------------------------------------------------------
S1063 = "hff_lenstool/abells1063/cats_gold/best.par"
#: keys whose deletion must be an error: the mass normalisation, the profile, the plane, the shear strength
_REQUIRED = {"profil", "v_disp", "z_lens", "gamma"}


@pytest.fixture(scope="module")
def s1063(shared_data):
    path = shared_data / S1063
    text = path.read_text()
    model = model_from_par(read_par(path, text=text))
    return path, text, model.fingerprint()


def _blocks(lines) -> list:
    """Per line, the index of the potentiel block it belongs to (its 'end' line included), None outside."""
    out, n, inside = [], -1, False
    for raw in lines:
        t = raw.split()
        if t and t[0] == "potentiel":
            n, inside = n + 1, True
            out.append(n)
        elif t and t[0] in ("runmode", "grille", "cosmologie", "champ", "image", "source", "limit", "potfile"):
            inside = False
            out.append(None)
        else:
            out.append(n if inside else None)
            if t and t[0] == "end":
                inside = False
    return out


def _par_outcome(path, text):
    try:
        return model_from_par(read_par(path, text=text)).fingerprint()
    except FileFormatError as exc:
        assert _names_file(exc, path), exc
        return None


@FAST
@given(st.data())
def test_par_truncation_is_always_an_error(s1063, data):
    path, text, _ = s1063
    lines = text.splitlines()
    k = data.draw(st.integers(1, len(lines) - 1))
    assert _par_outcome(path, "\n".join(lines[:k])) is None     # 'fini' is the last line: any cut loses it


@FAST
@given(st.data())
def test_par_line_deletion_is_an_error_or_changes_one_potential(s1063, data):
    path, text, fp0 = s1063
    lines = text.splitlines()
    i = data.draw(st.integers(0, len(lines) - 1))
    words = lines[i].split()
    fp = _par_outcome(path, "\n".join(lines[:i] + lines[i + 1:]))
    if fp is None:
        return
    key = words[0] if words else ""
    blk = _blocks(lines)[i]
    assert key not in _REQUIRED or blk is None, f"deleting {lines[i]!r} gave a model"
    assert fp["frame"] == fp0["frame"] and fp["cosmology"] == fp0["cosmology"] and fp["z_planes"] == fp0["z_planes"]
    flat0 = [p for pl in fp0["planes"] for p in pl]
    flat = [p for pl in fp["planes"] for p in pl]
    assert len(flat) == len(flat0), f"deleting line {i + 1} {lines[i]!r} changed the number of potentials"
    changed = [j for j, (a, b) in enumerate(zip(flat0, flat)) if a != b]
    assert changed == [] or changed == [blk], f"deleting line {i + 1} {lines[i]!r} changed potentials {changed}"


@FAST
@given(st.data(), st.sampled_from(["nan", "inf", "-inf", "1e999", "x", "1.2.3", "--", "0x1g"]))
def test_par_value_perturbation_is_an_error(s1063, data, junk):
    path, text, _ = s1063
    lines = text.splitlines()
    blk = _blocks(lines)
    cand = [i for i, raw in enumerate(lines) if blk[i] is not None and len(raw.split()) == 2
            and raw.split()[0] not in ("end", "potentiel")]
    i = data.draw(st.sampled_from(cand))
    key = lines[i].split()[0]
    lines[i] = f"\t{key} {junk}"
    assert _par_outcome(path, "\n".join(lines)) is None


@FAST
@given(st.data())
def test_par_misspelt_key_is_an_error_or_reads_as_lenstool_does(s1063, data):
    path, text, fp0 = s1063
    lines = text.splitlines()
    blk = _blocks(lines)
    cand = [i for i, raw in enumerate(lines) if blk[i] is not None and len(raw.split()) >= 2
            and raw.split()[0] not in ("end", "potentiel")]
    i = data.draw(st.sampled_from(cand))
    key, *vals = lines[i].split()
    pos = data.draw(st.integers(0, len(key)))
    bad = key[:pos] + data.draw(st.sampled_from("qzjw")) + key[pos:]
    lines[i] = "\t" + " ".join([bad] + vals)
    fp = _par_outcome(path, "\n".join(lines))
    # Lenstool reads any key starting with 'mag' as mag (r_potentiel.c, strncmp 3): then the same model
    assert fp is None or (bad.startswith("mag") and fp == fp0), lines[i]


# ---------------------------------------------------------------------------------------------
# HFF deflection maps
# ---------------------------------------------------------------------------------------------
WILLIAMS = "hff_williams_v4/hlsp_frontier_model_abell370_williams_v4_{}-arcsec-deflect.fits"
_STRUCTURAL = {"SIMPLE", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "EXTEND", "END"}


@pytest.fixture(scope="module")
def williams(shared_data, tmp_path_factory):
    d = tmp_path_factory.mktemp("williams")
    xs, ys = (shared_data / WILLIAMS.format(a) for a in "xy")
    lens = read_hff_maps(xs, ys, z_lens=0.375)
    return xs, ys, lens, d


def _same_map(a, b) -> bool:
    return (np.array_equal(np.asarray(a.alpha_east), np.asarray(b.alpha_east))
            and np.array_equal(np.asarray(a.alpha_north), np.asarray(b.alpha_north))
            and tuple(a.pix_from_frame) == tuple(b.pix_from_frame)
            and (a.frame.ra0_deg, a.frame.dec0_deg) == (b.frame.ra0_deg, b.frame.dec0_deg))


def _map_outcome(xp, yp):
    try:
        return read_hff_maps(xp, yp, z_lens=0.375)
    except FileFormatError as exc:
        assert _names_file(exc, xp) or _names_file(exc, yp), exc
        return None


@FAST
@given(st.data())
def test_map_header_card_deletion_is_an_error_or_the_same_model(williams, data):
    xs, ys, lens0, d = williams
    which = data.draw(st.sampled_from("xy"))
    src = xs if which == "x" else ys
    with fits.open(src) as hdul:
        keys = [k for k in hdul[0].header.keys() if k not in _STRUCTURAL]
    key = data.draw(st.sampled_from(keys))
    bad = d / f"del_{which}-arcsec-deflect.fits"
    with fits.open(src) as hdul:
        hdul[0].header.remove(key)
        hdul.writeto(bad, overwrite=True)
    out = _map_outcome(bad, ys) if which == "x" else _map_outcome(xs, bad)
    assert out is None or _same_map(out, lens0), f"deleting {key} from the {which} map changed the model"


@FAST
@given(st.data())
def test_map_truncation_is_an_error_or_the_same_model(williams, data):
    xs, ys, lens0, d = williams
    raw = xs.read_bytes()
    k = data.draw(st.integers(0, len(raw) - 1))
    bad = d / "cut_x-arcsec-deflect.fits"
    bad.write_bytes(raw[:k])
    out = _map_outcome(bad, ys)
    # a cut inside the zero padding after the last data byte loses nothing
    assert out is None or _same_map(out, lens0), f"cut at byte {k} of {len(raw)} read as a different model"


@FAST
@given(st.data(), st.sampled_from([np.nan, np.inf, -np.inf]))
def test_map_non_finite_pixel_is_an_error(williams, data, value):
    xs, ys, _, d = williams
    with fits.open(xs) as hdul:
        arr = np.array(hdul[0].data)
        j = data.draw(st.integers(0, arr.shape[0] - 1))
        i = data.draw(st.integers(0, arr.shape[1] - 1))
        arr[j, i] = value
        bad = d / "nan_x-arcsec-deflect.fits"
        fits.PrimaryHDU(arr, header=hdul[0].header).writeto(bad, overwrite=True)
    assert _map_outcome(bad, ys) is None


def test_map_swapped_or_sign_flipped_pair_is_refused(williams):
    xs, ys, _, d = williams
    # swapped by name: refused before reading
    with pytest.raises(FileFormatError, match="swapped"):
        read_hff_maps(ys, xs, z_lens=0.375)
    # swapped with neutral names: refused by physics (the curl of a deflection field vanishes)
    a, b = d / "a.fits", d / "b.fits"
    shutil.copy(ys, a)
    shutil.copy(xs, b)
    with pytest.raises(FileFormatError, match=r"look swapped.*curl"):
        read_hff_maps(a, b, z_lens=0.375, unit="arcsec")
    # one component with the wrong sign is not a gradient either
    with fits.open(xs) as hdul:
        fits.PrimaryHDU(-np.asarray(hdul[0].data), header=hdul[0].header).writeto(a, overwrite=True)
    shutil.copy(ys, b)
    with pytest.raises(FileFormatError, match="not a deflection field"):
        read_hff_maps(a, b, z_lens=0.375, unit="arcsec")


# ---------------------------------------------------------------------------------------------
# source TOML files
# ---------------------------------------------------------------------------------------------
_SOURCE_FILES = sorted(BUILTIN_SOURCES.glob("*.toml"))
_FIELDS = ("name", "z", "cluster", "ra_deg", "dec_deg", "images", "log_mstar_image", "log_mstar_image_err",
           "mu_image", "mu_image_err", "inc_deg", "inc_sigma_deg", "pa_deg", "pa_sigma_deg", "notes")


def _source_outcome(path):
    try:
        return read_source(path)
    except FileFormatError as exc:
        assert _names_file(exc, path), exc
        return None


def _changed_fields(a, b) -> set:
    return {f for f in _FIELDS if getattr(a, f) != getattr(b, f)}


def _keys_on(line: str) -> set:
    """Source fields a TOML line can set (its key, or an image of the images array)."""
    t = line.split("=", 1)[0].strip()
    if line.strip().startswith("{") or t == "images":
        return {"images", "ra_deg", "dec_deg"}
    return {t} if t in _FIELDS else set()


@FAST
@given(st.sampled_from(_SOURCE_FILES), st.data(), st.booleans())
def test_source_line_removal_changes_only_what_the_removed_lines_set(tmp_path, path, data, cut):
    """One line deleted, or the file cut at a line (``cut``): an error, or only those lines' fields change."""
    intact = read_source(path)
    lines = path.read_text().splitlines()
    i = data.draw(st.integers(0, len(lines) - 1))
    removed = lines[i:] if cut else [lines[i]]
    p = tmp_path / path.name
    p.write_text("\n".join(lines[:i] + ([] if cut else lines[i + 1:])) + "\n")
    s = _source_outcome(p)
    if s is not None:
        changed = _changed_fields(intact, s)
        allowed = set().union(*(_keys_on(line) for line in removed))
        assert changed <= allowed, f"removing {removed[:3]!r} changed {changed}"


@FAST
@given(st.sampled_from(_SOURCE_FILES), st.data())
def test_source_misspelt_key_or_wrong_type_is_an_error(tmp_path, path, data):
    lines = path.read_text().splitlines()
    cand = [i for i, raw in enumerate(lines) if "=" in raw and not raw.lstrip().startswith(("#", "{"))
            and raw.split("=", 1)[0].strip() not in ("images",)]
    i = data.draw(st.sampled_from(cand))
    key, val = (t.strip() for t in lines[i].split("=", 1))
    if data.draw(st.booleans()):
        pos = data.draw(st.integers(0, len(key)))
        lines[i] = f"{key[:pos]}{data.draw(st.sampled_from('qzjw'))}{key[pos:]} = {val}"
    else:
        try:
            v = tomllib.loads(f"v = {val}")["v"]
        except tomllib.TOMLDecodeError:
            return
        if isinstance(v, str):
            lines[i] = f"{key} = 3.5" if key not in ("name", "cluster", "notes", "lens_model", "catalogue",
                                                    "system", "cosmology", "method", "status", "pa_convention",
                                                    "pa_published_convention") else f"{key} = true"
        else:
            lines[i] = f'{key} = "{val}"'
    p = tmp_path / path.name
    p.write_text("\n".join(lines) + "\n")
    assert _source_outcome(p) is None, lines[i]


# ---------------------------------------------------------------------------------------------
# SimulationSet chunks and emulator JSON (written by the package: a checksum guards every number)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def chunk(tmp_path_factory):
    d = tmp_path_factory.mktemp("chunk")
    ds = synthetic_simset(hrandom.key(3), 400, seed=3)
    p = write_chunk(ds, d / "demo__lens__c0000.nc")
    return p, open_simsets(p)


def _simset_outcome(p):
    try:
        return open_simsets(p)
    except (FileFormatError, HilensError) as exc:
        assert _names_file(exc, p), exc
        return None


def _same_simset(a, b) -> bool:
    return all(np.array_equal(a[v].values, b[v].values) for v in a.data_vars) and set(a.data_vars) == set(
        b.data_vars) and {k: str(v) for k, v in a.attrs.items()} == {k: str(v) for k, v in b.attrs.items()}


@FAST
@given(st.data())
def test_chunk_byte_perturbation_is_an_error_or_the_same_data(tmp_path, chunk, data):
    p0, ds0 = chunk
    raw = bytearray(p0.read_bytes())
    op = data.draw(st.sampled_from(["flip", "cut"]))
    if op == "flip":
        k = data.draw(st.integers(0, len(raw) - 1))
        raw[k] ^= data.draw(st.integers(1, 255))
    else:
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    p = tmp_path / p0.name
    p.write_bytes(bytes(raw))
    out = _simset_outcome(p)
    assert out is None or _same_simset(out, ds0)


@FAST
@given(st.data())
def test_chunk_value_or_attribute_change_is_an_error(tmp_path, chunk, data):
    p0, _ = chunk
    ds = xr.load_dataset(p0, engine="netcdf4")
    if data.draw(st.booleans()):
        v = data.draw(st.sampled_from(sorted(ds.data_vars)))
        i = data.draw(st.integers(0, ds.sizes["draw"] - 1))
        arr = ds[v].values.copy()
        arr[i] = np.nextafter(arr[i], np.inf) if arr.dtype.kind == "f" else arr[i] + 1
        ds[v].values[:] = arr
    else:
        k = data.draw(st.sampled_from(sorted(a for a in ds.attrs if a != CHECKSUM_ATTR)))
        if data.draw(st.booleans()):
            del ds.attrs[k]
        else:
            ds.attrs[k] = str(ds.attrs[k]) + "x"
    p = tmp_path / p0.name
    ds.to_netcdf(p, engine="netcdf4")
    assert _simset_outcome(p) is None


@pytest.fixture(scope="module")
def emulator_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("emu")
    ds = synthetic_simset(hrandom.key(5), 1500, seed=5)
    emu = fit_emulator(ds, adam_steps=150, lbfgs_steps=0)
    return emu.save(d / "emu.json"), emu


def _paths(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))


@FAST
@given(st.data())
def test_emulator_json_perturbation_is_an_error_or_the_same_emulator(tmp_path, emulator_file, data):
    p0, emu0 = emulator_file
    text = p0.read_text()
    d = json.loads(text)
    op = data.draw(st.sampled_from(["delete", "number", "cut", "rename"]))
    if op == "cut":
        out_text = text[: data.draw(st.integers(0, len(text) - 1))]
    else:
        path = data.draw(st.sampled_from(list(_paths(d))))
        parent = d
        for k in path[:-1]:
            parent = parent[k]
        if op == "delete":
            del parent[path[-1]]
        elif op == "rename":
            parent[path[-1] + "_"] = parent.pop(path[-1])
        else:
            v = parent[path[-1]]
            if isinstance(v, bool) or not isinstance(v, (int, float, list)):
                return
            if isinstance(v, list):
                if not v or not isinstance(v[0], (int, float)):
                    return
                v[0] = v[0] * (1 + 1e-12) + 1e-300
            else:
                parent[path[-1]] = v * (1 + 1e-12) + 1e-300 if isinstance(v, float) else v + 1
        out_text = json.dumps(d, indent=1)
    p = tmp_path / "emu.json"
    p.write_text(out_text)
    try:
        emu = load_emulator(p)
    except FileFormatError as exc:
        assert _names_file(exc, p), exc
        return
    y, x = np.linspace(0.2, 1.2, 5), np.linspace(8.1, 10.9, 5)
    assert np.array_equal(np.asarray(emu.log_prob(y, x)), np.asarray(emu0.log_prob(y, x)))
    assert emu.provenance == emu0.provenance and emu.mhi_range == emu0.mhi_range
