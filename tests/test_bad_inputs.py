"""Faulty inputs a new user meets, each with what it must give (issue "Nothing silently wrong").

Every case here is a row of ``docs/bad-inputs.md``; ``test_doc_table_lists_every_case`` keeps the table and
these cases the same, so the table is what the code does. A case passes when the input gives the named
error (type and message) before any work, or, for the inputs that must now work, the right result.
"""
from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from astropy.io import fits

from hilens_infer import random as hrandom
from hilens_infer.errors import FileFormatError, FootprintError, InputError

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "bad-inputs.md"
GOOD_SOURCE = "name = 'b'\nz = 1.0\n[position]\nra_deg = 10.0\ndec_deg = 0.0\n"


@dataclass(frozen=True)
class Case:
    id: str
    input: str          # what was tried (the doc's second column)
    gives: str          # what it gives (the doc's third column)
    run: Callable       # run(tmp_path, shared_data, capsys) -> None; raises pytest failures on a wrong outcome
    data: bool = False  # needs ../shared/data


def _raises(exc, pattern, fn):
    with pytest.raises(exc, match=pattern):
        fn()


def _cli_exit2(argv, pattern, capsys):
    from hilens_infer.cli import main

    with pytest.raises(SystemExit) as ei:
        main(argv)
    assert ei.value.code == 2
    assert re.search(pattern, capsys.readouterr().err), pattern


# ---- the cases ------------------------------------------------------------------------------
def _par_without(shared, tmp, drop: str, block: str):
    src = shared / "hff_lenstool/abells1063/cats_gold/best.par"
    lines = src.read_text().splitlines()
    out, inside = [], False
    for raw in lines:
        t = raw.split()
        if t[:2] == ["potentiel", block]:
            inside = True
        elif t and t[0] == "end":
            inside = False
        if inside and t and t[0] == drop:
            continue
        out.append(raw)
    # beside the original, so that its potfile catalogues are found
    p = tmp / "best.par"
    for f in src.parent.iterdir():
        if f.suffix in (".cat", ".dat", ".txt") and not (tmp / f.name).exists():
            (tmp / f.name).symlink_to(f)
    p.write_text("\n".join(out) + "\n")
    return p


def case_par_no_vdisp(tmp, shared, capsys):
    from hilens_infer.lens.lenstool import read_lenstool
    p = _par_without(shared, tmp, "v_disp", "O1")
    _raises(FileFormatError, r"best.par:23: 'potentiel O1'.*no 'v_disp' line", lambda: read_lenstool(p))


def case_par_shear_no_gamma(tmp, shared, capsys):
    from hilens_infer.lens.lenstool import read_lenstool
    p = _par_without(shared, tmp, "gamma", "O2")
    _raises(FileFormatError, r"profil 14 \(external shear\) has no 'gamma'", lambda: read_lenstool(p))


def case_par_truncated(tmp, shared, capsys):
    from hilens_infer.lens.lenstool import read_lenstool
    src = shared / "hff_lenstool/abells1063/cats_gold/best.par"
    lines = src.read_text().splitlines()
    p = tmp / "best.par"
    p.write_text("\n".join(lines[:lines.index("potentiel O4")]) + "\n")   # between two blocks
    _raises(FileFormatError, r"best.par:\d+: the file ends without 'fini'", lambda: read_lenstool(p))


_WX = "hff_williams_v4/hlsp_frontier_model_abell370_williams_v4_{}-arcsec-deflect.fits"


def case_hff_swapped(tmp, shared, capsys):
    from hilens_infer.lens.registry import load_lens
    x, y = (shared / _WX.format(a) for a in "xy")
    _raises(FileFormatError, r"swapped.*give the x map first", lambda: load_lens(f"{y},{x}", z_lens=0.375))
    a, b = tmp / "a.fits", tmp / "b.fits"                      # names that say nothing: the curl says it
    shutil.copy(y, a)
    shutil.copy(x, b)
    from hilens_infer.lens.deflection_map import read_hff_maps
    _raises(FileFormatError, r"look swapped: .*median\|curl\|/median\|grad alpha\|", lambda: read_hff_maps(a, b, 0.375,
                                                                                               unit="arcsec"))


def case_hff_single_map(tmp, shared, capsys):
    from hilens_infer.lens.registry import load_lens
    x = shared / _WX.format("x")
    for spec in (str(x), f"{x},"):
        _raises(InputError, r"come as a pair.*X.fits,Y.fits \(e.g. --lens .*y-arcsec-deflect.fits\)",
                lambda: load_lens(spec, z_lens=0.375))


def case_hff_missing_crpix(tmp, shared, capsys):
    from hilens_infer.lens.deflection_map import read_hff_maps
    x, y = (shared / _WX.format(a) for a in "xy")
    bad = tmp / "bad_x-arcsec-deflect.fits"
    with fits.open(x) as h:
        h[0].header.remove("CRPIX1")
        h.writeto(bad)
    _raises(FileFormatError, r"bad_x-arcsec-deflect.fits: incomplete WCS: missing CRPIX1",
            lambda: read_hff_maps(bad, y, 0.375))


def _source(tmp, text):
    from hilens_infer.sources import read_source
    p = tmp / "src.toml"
    p.write_text(text)
    return lambda: read_source(p)


def case_source_misspelt_table(tmp, shared, capsys):
    _raises(FileFormatError, r"src.toml:6: unknown key 'orientaton'.*did you mean 'orientation'",
            _source(tmp, GOOD_SOURCE + "[orientaton]\ninc_deg = 80\n"))


def case_source_unknown_key(tmp, shared, capsys):
    _raises(FileFormatError, r"src.toml:3: unknown key 'redshift'", _source(tmp, GOOD_SOURCE.replace(
        "z = 1.0\n", "z = 1.0\nredshift = 1.0\n")))


def case_source_misspelt_key(tmp, shared, capsys):
    _raises(FileFormatError, r"unknown key 'log_mstar_imag' in \[stellar_mass\].*did you mean 'log_mstar_image'",
            _source(tmp, GOOD_SOURCE + "[stellar_mass]\nlog_mstar_imag = 10.0\nmu_image = 4.0\n"))


def case_source_wrong_type(tmp, shared, capsys):
    _raises(FileFormatError, r"\[orientation\] inc_deg must be a number", _source(
        tmp, GOOD_SOURCE + "[orientation]\ninc_deg = '80'\n"))


def case_lens_descriptor_unknown_key(tmp, shared, capsys):
    from hilens_infer.lens.registry import load_lens
    p = tmp / "mine.toml"
    p.write_text("name = 'mine'\nz_lens = 0.3\nspec = 'sis:theta_e=20'\nteem = 'x'\n")
    _raises(FileFormatError, r"mine.toml:4: unknown key 'teem'.*did you mean 'team'", lambda: load_lens(str(p)))


def case_reconstruct_out_unwritable(tmp, shared, capsys):
    (tmp / "afile").write_text("x")
    emu = tmp / "emu.json"
    emu.write_text("{}")
    # refused while the arguments are parsed: before the emulator is read or anything is sampled
    _cli_exit2(["reconstruct", "--emulators", str(emu), "--flux", "100", "--sigma", "20",
                "--out", str(tmp / "afile" / "post.nc")], r"--out: .*afile is a file, not a folder", capsys)


def case_reconstruct_out_new_folder(tmp, shared, capsys):
    from hilens_infer.cli._paths import output_file
    out = tmp / "new" / "deeper" / "post.nc"
    assert output_file(".nc")(str(out)) == str(out) and out.parent.is_dir()


def case_simulate_out_is_file(tmp, shared, capsys):
    f = tmp / "sims.nc"
    f.write_text("x")
    _cli_exit2(["simulate", "demo-source", "--lens", "demo-cluster", "--n", "10", "--out", str(f)],
               r"--out: .*sims.nc is a file; give a folder", capsys)


def case_emulate_folder(tmp, shared, capsys):
    from hilens_infer.emulator import fit_emulator
    from hilens_infer.simset import synthetic_simset
    from hilens_infer.simulate.files import write_chunk
    ds = synthetic_simset(hrandom.key(1), 600, seed=1)
    for k, sl in enumerate((slice(0, 300), slice(300, 600))):
        write_chunk(ds.isel(draw=sl), tmp / f"s__t__c{k:04d}.nc")
    emu = fit_emulator(tmp, adam_steps=20, lbfgs_steps=0)
    assert emu.provenance["n_draws"] == 600


def case_validate_thin_bins(tmp, shared, capsys):
    from hilens_infer.emulator import fit_emulator, validate_emulator
    from hilens_infer.simset import synthetic_simset
    ds = synthetic_simset(hrandom.key(2), 600, seed=2)
    emu = fit_emulator(ds, adam_steps=20, lbfgs_steps=0)
    held = synthetic_simset(hrandom.key(3), 30, seed=3)
    _raises(InputError, r"needs >= 10 held-out draws in every one of the 5 mass bins.*fewer bins",
            lambda: validate_emulator(emu, held, n_bins=5))


def case_footprint_edge(tmp, shared, capsys):
    from hilens_infer.lens.registry import load_lens
    from hilens_infer.raytrace import build_source_plane_grid
    x, y = (shared / _WX.format(a) for a in "xy")
    lens = load_lens(f"{x},{y}", z_lens=0.375)
    _raises(FootprintError, r"footprint.*--prior uniform:LO,HI",
            lambda: build_source_plane_grid(lens, 0.725, (2.3, 6.7), 60.0))


def case_posterior_from_netcdf(tmp, shared, capsys):
    import arviz as az

    from hilens_infer.infer import save_posterior
    idata = az.from_dict(posterior={"log_mhi": hrandom.rng(0).normal(9.5, 0.1, (2, 50))})
    p = save_posterior(idata, tmp / "sub" / "posterior.nc")
    back = az.from_netcdf(str(p))                        # the documented way, default engine
    assert np.array_equal(back.posterior["log_mhi"].values, idata.posterior["log_mhi"].values)


def case_chunk_changed(tmp, shared, capsys):
    import xarray as xr

    from hilens_infer.simset import open_simsets, synthetic_simset
    from hilens_infer.simulate.files import write_chunk
    p = write_chunk(synthetic_simset(hrandom.key(4), 50, seed=4), tmp / "s__t__c0000.nc")
    ds = xr.load_dataset(p)
    ds["mu"].values[7] *= 1.01
    ds.to_netcdf(tmp / "s__t__c0001.nc")
    _raises(FileFormatError, r"s__t__c0001.nc: checksum mismatch", lambda: open_simsets(tmp / "s__t__c0001.nc"))


def case_emulator_unknown_key(tmp, shared, capsys):
    import json

    from hilens_infer.emulator import fit_emulator, load_emulator
    from hilens_infer.simset import synthetic_simset
    emu = fit_emulator(synthetic_simset(hrandom.key(5), 400, seed=5), adam_steps=10, lbfgs_steps=0)
    d = emu.to_dict()
    d["model"]["sd_flor_dex"] = d["model"].pop("sd_floor_dex")
    p = tmp / "emu.json"
    p.write_text(json.dumps(d))
    _raises(FileFormatError, r"emu.json: unknown key 'sd_flor_dex' in \[model\].*did you mean 'sd_floor_dex'",
            lambda: load_emulator(p))
    d = emu.to_dict()
    d["model"]["y_loc"] += 1e-9
    p.write_text(json.dumps(d))
    _raises(FileFormatError, r"emu.json: checksum mismatch", lambda: load_emulator(p))


CASES = [
    Case("par-no-vdisp", "Lenstool `potentiel` (dPIE) without its `v_disp` line (S1063 gold, O1)",
         "FileFormatError naming file, line and block: no mass normalisation (was: v_disp = 0, mu 16.6 -> 1.5)",
         case_par_no_vdisp, data=True),
    Case("par-shear-no-gamma", "external shear (profil 14) without `gamma`",
         "FileFormatError: the shear strength has no default", case_par_shear_no_gamma, data=True),
    Case("par-truncated", "best.par cut between two `potentiel` blocks (no `fini`)",
         "FileFormatError: the file ends without 'fini' (was: a model without the later potentials)",
         case_par_truncated, data=True),
    Case("hff-swapped", "HFF maps given as `Y.fits,X.fits` (by name, or renamed so names say nothing)",
         "FileFormatError: swapped (file names; else median curl / median grad alpha 0.33 against 3e-6) (was: mu 2.55 for 16.6)",
         case_hff_swapped, data=True),
    Case("hff-single", "one HFF map: `--lens X.fits` or `X.fits,`",
         "InputError: maps come as a pair, with the pair to type when the y twin exists", case_hff_single_map, data=True),
    Case("hff-no-crpix", "HFF map header without CRPIX1", "FileFormatError: incomplete WCS, names the card",
         case_hff_missing_crpix, data=True),
    Case("toml-table-typo", "source TOML `[orientaton] inc_deg = 80`",
         "FileFormatError with line: unknown key, did you mean 'orientation' (was: random inclinations)",
         case_source_misspelt_table),
    Case("toml-unknown-key", "source TOML `redshift = 1.0`", "FileFormatError with line: unknown key, known keys "
         "listed (was: accepted)", case_source_unknown_key),
    Case("toml-key-typo", "source TOML `log_mstar_imag = 10.0`",
         "FileFormatError: did you mean 'log_mstar_image' (was: 'not known')", case_source_misspelt_key),
    Case("toml-wrong-type", "source TOML `inc_deg = '80'`", "FileFormatError: must be a number",
         case_source_wrong_type),
    Case("lens-toml-typo", "lens descriptor TOML with `teem =`", "FileFormatError with line: did you mean 'team'",
         case_lens_descriptor_unknown_key),
    Case("out-unwritable", "`hilens reconstruct --out afile/post.nc` (a file where a folder must be)",
         "exit 2 while the arguments are parsed, before any sampling (was: traceback after sampling)",
         case_reconstruct_out_unwritable),
    Case("out-new-folder", "`--out missing_dir/post.nc`", "works: the folder is created and probed first",
         case_reconstruct_out_new_folder),
    Case("simulate-out-file", "`hilens simulate --out` onto an existing file",
         "exit 2 while the arguments are parsed (was: FileExistsError after 15 s)", case_simulate_out_is_file),
    Case("emulate-folder", "`hilens emulate DIR` on the folder `simulate --out DIR` wrote",
         "works: every chunk in it (was: 'SimulationSet file not found')", case_emulate_folder),
    Case("validate-thin-bins", "`emulate validate` with 30 held-out draws in 5 bins",
         "InputError: needs >= 10 per bin, counts and a bin number to use (was: all-NaN table, FAIL)",
         case_validate_thin_bins),
    Case("footprint-edge", "images of a large disk reach the map edge",
         "FootprintError naming the CLI options (--prior upper bound, a larger map), not a Python setting",
         case_footprint_edge, data=True),
    Case("posterior-netcdf", "`az.from_netcdf('posterior.nc')` after `pip install -e .`",
         "works (h5py is a dependency); posteriors are written atomically", case_posterior_from_netcdf),
    Case("chunk-changed", "SimulationSet chunk with one mu changed after it was written",
         "FileFormatError: checksum mismatch", case_chunk_changed),
    Case("emulator-typo", "emulator JSON with a misspelt key, or one number changed",
         "FileFormatError: unknown key with the nearest one; checksum mismatch", case_emulator_unknown_key),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case, tmp_path, capsys, request):
    shared = request.getfixturevalue("shared_data") if case.data else None
    case.run(tmp_path, shared, capsys)


def _doc_rows() -> dict:
    rows = {}
    for line in DOC.read_text().splitlines():
        m = re.match(r"^\| `([a-z0-9-]+)` \| (.*) \| (.*) \|$", line)
        if m:
            rows[m.group(1)] = (m.group(2).strip(), m.group(3).strip())
    return rows


def test_doc_table_lists_every_case():
    from test_bad_inputs_2 import CASES as CASES_2   # round two (issue 23)

    rows = _doc_rows()
    cases = CASES + CASES_2
    assert set(rows) == {c.id for c in cases}, ("docs/bad-inputs.md and tests/test_bad_inputs*.py list other "
                                                "cases")
    for c in cases:
        assert rows[c.id] == (c.input, c.gives), f"docs/bad-inputs.md row {c.id} differs from the test's case"
