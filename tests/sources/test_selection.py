"""Catalogue selection on a synthetic HFF-DeepSpace field (Shipley et al. 2018 file formats: 3D-HST-style
``.cat``, EAZY ``.zout``, FAST ``.fout``): every criterion removes its own objects, multiple images merge."""
import math

import numpy as np
import pytest

from hilens_infer.cosmology import PLANCK15
from hilens_infer.errors import FileFormatError
from hilens_infer.hi.scaling import MADDOX2015
from hilens_infer.lens.parametric import parse_lens_spec
from hilens_infer.raytrace import find_images
from hilens_infer.sources import (SelectionCriteria, format_counts, read_hffds, read_source, read_table,
                                  select_sources, write_selected)

SIS_SPEC = "sis:theta_e=20,ra=39.97134,dec=-1.58226,z=0.375"
RA0, DEC0 = 39.97134, -1.58226

CAT_COLS = ("id x y ra dec faper_F160W eaper_F160W f_F160W e_F160W z_spec star_flag kron_radius use_phot "
            "near_star nexp_f160w mu_cats").split()
ZOUT_COLS = ("id z_spec z_a z_m1 chi_a z_p chi_p z_m2 odds l68 u68 l95 u95 l99 u99 nfilt q_z z_peak peak_prob "
             "z_mc").split()
FOUT_HEADER = """# FAST version: 0.9b
# Photometric catalog file: synthetic.cat
# Library:      Bruzual & Charlot (2003)
# ltau: log[tau/yr], lage: log[age/yr], lmass: log[mass/Msol], lsfr: log[sfr/(Msol/yr)]
#    id         z      ltau     metal      lage        Av     lmass      lsfr     lssfr      la2t      chi2
"""


def _objects():
    """(id, dx, dy [arcsec], use_phot, star_flag, z_spec, z_peak, l68, u68, lmass, mu) and what each tests."""
    lens = parse_lens_spec(SIS_SPEC)
    pair = find_images(lens, 3.0, 4.0, 1.2, pixel_arcsec=0.5, region=(-40, 40, -40, 40))
    assert pair.shape[0] == 2
    rows = [
        (1, 30, 0, 1, 0, 0.8, 0.8, 0.78, 0.82, 11.0, 6.0),       # passes everything
        (2, 35, 20, 0, 0, 1.0, 1.0, 0.98, 1.02, 11.0, 6.0),      # (i) use_phot = 0
        (3, -35, 20, 1, 1, 1.0, 1.0, 0.98, 1.02, 11.0, 6.0),     # (ii) a star
        (4, 150, 0, 1, 0, 1.0, 1.0, 0.98, 1.02, 11.0, 6.0),      # (iii) outside the 100" map
        (20005, 0, -45, 1, 0, 1.0, 1.0, 0.98, 1.02, 11.0, 6.0),  # (iv) cluster member (id > 20000)
        (6, -45, -45, 1, 0, -1, 1.0, 0.6, 1.4, 11.0, 6.0),       # (v) broad photo-z
        (7, 45, -45, 1, 0, -1, 1.0, 0.96, 1.04, 11.0, 6.0),      # photo-z good enough: kept
        (8, -70, 0, 1, 0, 0.39, 0.39, 0.38, 0.40, 11.0, 6.0),    # (vi) z < 0.375 + 0.04
        (9, 70, 60, 1, 0, 1.5, 1.5, 1.48, 1.52, 8.0, 1.2),       # (vii) faint
        (10, *pair[0], 1, 0, 1.2, 1.2, 1.18, 1.22, 10.6, 8.0),   # two images of one galaxy ...
        (11, *pair[1], 1, 0, 1.2, 1.2, 1.18, 1.22, 11.2, 3.0),   # ... keep this one (larger intrinsic M*)
        (12, -40, -80, 1, 0, 1.2, 1.2, 1.18, 1.22, 11.0, 6.0),   # same z, far away: its own source
        (13, -20, 70, 1, 0, 2.0, 2.0, 1.98, 2.02, 11.0, 20.0),   # passes (strongly magnified)
        (14, 50, 50, 1, 0, 1.0, 1.0, 0.98, 1.02, 11.0, 4.0),     # literature system 4 (kept) ...
        (15, -60, 10, 1, 0, 1.0, 1.0, 0.98, 1.02, 10.5, 4.0),    # ... merged by the image catalogue only
    ]
    return rows


def _write_field(d, drop_cat_column=None, drop_fout_id=None):
    rows = _objects()
    cos0 = math.cos(math.radians(DEC0))
    cat, zout, fout = [], [], []
    for (i, dx, dy, up, sf, zs, zp, l68, u68, lm, mu) in rows:
        ra, dec = RA0 + dx / 3600 / cos0, DEC0 + dy / 3600
        c = {"id": i, "x": 1000 + dx * 16, "y": 1000 + dy * 16, "ra": ra, "dec": dec, "faper_F160W": 1.0,
             "eaper_F160W": 0.1, "f_F160W": 2.0, "e_F160W": 0.1, "z_spec": zs, "star_flag": sf, "kron_radius": 3.5,
             "use_phot": up, "near_star": 0, "nexp_f160w": 4, "mu_cats": mu}
        cols = [k for k in CAT_COLS if k != drop_cat_column]
        cat.append(" ".join(f"{c[k]:.10g}" if isinstance(c[k], float) else str(c[k]) for k in cols))
        z = {"id": i, "z_spec": zs, "z_peak": zp, "l68": l68, "u68": u68}
        zout.append(" ".join(str(z.get(k, 0.5 if k != "nfilt" else 17)) for k in ZOUT_COLS))
        if i != drop_fout_id:
            fout.append(f"{i} {zp:.4f} 8.5 0.02 9.1 0.5 {lm:.3f} 0.5 -9.2 0.6 1.3")
    header = "# " + " ".join(k for k in CAT_COLS if k != drop_cat_column)
    (d / "field.cat").write_text(header + "\n" + "\n".join(cat) + "\n")
    (d / "field.zout").write_text("# " + " ".join(ZOUT_COLS) + "\n# EAZY $Rev: 34 $\n" + "\n".join(zout) + "\n")
    (d / "field.fout").write_text(FOUT_HEADER + "\n".join(fout) + "\n")
    (d / "mul.cat").write_text(f"4.1 {RA0 + 50 / 3600 / cos0:.10f} {DEC0 + 50 / 3600:.10f} 0.5 0.5 0 1.0 25\n"
                               f"4.2 {RA0 - 60 / 3600 / cos0:.10f} {DEC0 + 10 / 3600:.10f} 0.5 0.5 0 1.0 25\n")
    return d / "field.cat"


def test_reader_aligns_the_three_files(tmp_path):
    cat = read_hffds(_write_field(tmp_path))
    assert len(cat) == 15 and cat["id"][4] == 20005
    assert cat["lmass"][10] == pytest.approx(11.2)  # FAST header found under its comment lines
    assert cat.has("zout_z_spec") and cat.has("z_peak") and cat.has("mu_cats")
    t = read_table(tmp_path / "field.fout", ("id", "lmass"))
    assert t["lmass"].size == 15


def test_missing_columns_and_ids_are_named(tmp_path):
    with pytest.raises(FileFormatError, match=r"field.cat.*missing required column 'use_phot'"):
        read_hffds(_write_field(tmp_path, drop_cat_column="use_phot"))
    with pytest.raises(FileFormatError, match=r"field.fout.*1 id\(s\) of field.cat are missing here \(e.g. 7\)"):
        read_hffds(_write_field(tmp_path, drop_fout_id=7))
    bad = tmp_path / "bad.zout"
    bad.write_text("# id z_spec z_peak l68 u68\n1 0.5 0.5 0.4 0.6\n2 0.5 0.5\n")
    with pytest.raises(FileFormatError, match=r"bad.zout:3: expected 5 columns"):
        read_table(bad)
    bad.write_text("# id z_spec\n1 0.5 0.5 0.4 0.6\n")
    with pytest.raises(FileFormatError, match=r"bad.zout:2: no '#' header line naming the 5 columns"):
        read_table(bad)


def test_each_criterion_and_the_merging(tmp_path, capsys):
    cat = read_hffds(_write_field(tmp_path))
    lens = parse_lens_spec(SIS_SPEC)
    crit = SelectionCriteria.for_cluster("abell370")
    res = select_sources(cat, lens, crit, cluster="abell370", lens_spec=SIS_SPEC,
                         image_catalogue=tmp_path / "mul.cat")
    assert [n for _, n in res.counts] == [15, 14, 13, 12, 11, 10, 9, 7, 6]
    assert res.table == {"all": 15, "(i)-(iv)": 11, "(i)-(vi)": 9, "final": 6}
    kept = sorted(int(cat["id"][r]) for r in res.selected)
    assert kept == [1, 7, 11, 12, 13, 14]
    groups = {int(cat["id"][r]): sorted(int(cat["id"][g]) for g in grp) for r, grp in zip(res.selected, res.groups)}
    assert groups[11] == [10, 11] and groups[14] == [14, 15] and groups[1] == [1]
    # (vii): S = mu_im 10^<log M_HI(M*_im / mu_im)> / (49.7 D_L^2) > 5 Jy Hz, computed independently
    for r in res.selected:
        m_int = cat["lmass"][r] - math.log10(cat["mu_cats"][r])
        s = cat["mu_cats"][r] * 10 ** float(MADDOX2015(m_int)[0]) / (
            49.7 * float(PLANCK15.luminosity_distance_mpc(res.arrays["z"][r])) ** 2)
        assert s == pytest.approx(res.arrays["flux_pred_jyhz"][r]) and s > 5
    i9 = int(np.nonzero(cat["id"] == 9)[0][0])
    assert res.arrays["flux_pred_jyhz"][i9] < 5
    # the two images of the pair land on the same source-plane point (3, 4) arcsec
    i10, i11 = (int(np.nonzero(cat["id"] == k)[0][0]) for k in (10, 11))
    assert np.allclose(res.arrays["beta"][[i10, i11]], [3.0, 4.0], atol=0.02)
    paths = write_selected(res, tmp_path / "sources")
    assert len(paths) == 6
    s11 = read_source(tmp_path / "sources" / "abell370-11.toml")
    assert s11.z == 1.2 and s11.log_mstar_image == pytest.approx(11.2) and s11.mu_image == 3.0
    assert s11.extra["catalogue"]["merged_ids"] == [10, 11] and s11.images[0].id == "11"
    assert s11.source_offsets(lens) == pytest.approx(tuple(res.arrays["beta"][i11]), abs=1e-9)
    table = format_counts([res, res])
    assert "final" in table.splitlines()[0] and table.splitlines()[-1].split() == ["total", "30", "22", "18", "12"]


def test_magnification_from_the_lens_model(tmp_path):
    cat = read_hffds(_write_field(tmp_path))
    lens = parse_lens_spec(SIS_SPEC)
    res = select_sources(cat, lens, SelectionCriteria(z_cluster=0.375, mu_column="model"), cluster="abell370")
    eff = float(PLANCK15.lens_efficiency(0.375, 0.8))
    assert res.arrays["mu_im"][0] == pytest.approx(1 / (1 - eff * 20 / 30), rel=1e-6)  # SIS, theta = 30"
    assert "lens model" in res.arrays["mu_source"]


def test_cli_catalog_select(tmp_path, capsys):
    from hilens_infer.cli import main

    cat = _write_field(tmp_path)
    rc = main(["catalog", "select", str(cat), "--cluster", "abell370", "--lens", SIS_SPEC, "--out",
               str(tmp_path / "sel"), "--images", str(tmp_path / "mul.cat")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "(vii) predicted flux > 5 Jy Hz (final)" in out and "abell370" in out
    assert out.strip().splitlines()[-1].split() == ["abell370", "15", "11", "9", "6"]
    assert len(list((tmp_path / "sel").glob("*.toml"))) == 6
    assert main(["catalog", "select", str(cat), "--cluster", "nowhere", "--lens", SIS_SPEC, "--out", "x"]) == 2
