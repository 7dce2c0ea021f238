"""The survey: the Pagul et al. 2021 readers (as released and broken), the mapping onto criteria (i)-(vii), the
importance-weighted flux prediction, the catalogue's own magnifications recomputed, and `hilens survey` end to
end on a synthetic field behind an analytic lens (resume, refusal of another survey's folder)."""
import csv
import math

import numpy as np
import pytest
from scipy import stats

from hilens_infer import random as hrandom
from hilens_infer.cosmology import PLANCK15
from hilens_infer.errors import FileFormatError, InputError
from hilens_infer.hi.scaling import MADDOX2015, TabulatedRelation, read_brown2017, read_calette2018, relation_by_name
from hilens_infer.lens.parametric import parse_lens_spec
from hilens_infer.observe import observing_time_hours
from hilens_infer.raytrace import find_images
from hilens_infer.sources import SelectionCriteria, select_candidates
from hilens_infer.survey import (PagulCriteria, best_hours, check_pair, pagul_candidates, pagul_files,
                                 read_pagul_magnifications, read_pagul_photometry)
from hilens_infer.survey.pagul import PHOTOMETRY_COLUMNS, system_of_name
from hilens_infer.survey.predict import (ModelDraws, importance_weights, log_mhi_prior_density, predict_flux,
                                         proposal_for, weighted_quantiles)

RA0, DEC0 = 39.97134, -1.58226
SIS = f"sis:theta_e=20,ra={RA0},dec={DEC0},z=0.375"


# ---------------------------------------------------------------------------------------------
# synthetic release-format files
# ---------------------------------------------------------------------------------------------
def _row(ident, dx, dy, z, lo, hi, mass, chi=20.0, nband=10, otype="", zspec="", usable="False", qual="",
         sep="", name=""):
    cos0 = math.cos(math.radians(DEC0))
    r = dict.fromkeys(PHOTOMETRY_COLUMNS, "")
    r.update({"IDENT": str(ident), "RA": f"{RA0 + dx / 3600 / cos0:.8f}", "DEC": f"{DEC0 + dy / 3600:.8f}",
              "Z_BEST": str(z), "Z_BEST68_LOW": str(lo), "Z_BEST68_HIGH": str(hi), "CHI_BEST": str(chi),
              "CHI_STAR": "1000000000.0", "NBAND_USED": str(nband), "MASS_MED": str(mass), "FIELD": "A370clu",
              "SIMBAD_OTYPE": otype, "SIMBAD_ZSPEC": str(zspec), "SIMBAD_RVZ_QUAL": qual,
              "SIMBAD_MATCH_SEP_ARCSEC": str(sep), "SIMBAD_ZSPEC_USABLE_FOR_LENSING": usable,
              "SIMBAD_MAIN_ID": name})
    return r


def _field_rows():
    """Rows and what each tests (SIS at the reference, theta_E = 20")."""
    lens = parse_lens_spec(SIS)
    pair = find_images(lens, 3.0, 4.0, 1.2, pixel_arcsec=0.5, region=(-40, 40, -40, 40))
    assert pair.shape[0] == 2
    return [
        _row(1, 30, 0, 0.8, 0.78, 0.82, 11.0),                                 # kept
        _row(2, 35, 20, 1.0, 0.98, 1.02, 11.0, nband=6),                       # (i) too few bands
        _row(3, -35, 20, 1.0, 0.98, 1.02, 11.0, chi=500.0),                    # (i) bad fit (chi2/band 50)
        _row(4, -35, -20, 1.0, 0.98, 1.02, 11.0, otype="*"),                   # (ii) a SIMBAD star
        _row(5, 150, 0, 1.0, 0.98, 1.02, 11.0),                                # (iii) outside the 100" box
        _row(6, 0, -45, 0.38, 0.30, 0.45, 11.0),                               # (iv) photo-z interval holds z_cl
        _row(7, 10, -60, 0.9, 0.5, 1.3, 11.0, otype="GiC"),                    # (iv) SIMBAD: galaxy in cluster
        _row(8, -45, -45, 1.0, 0.6, 1.4, 11.0),                                # (v) broad photo-z
        _row(9, 45, -45, 3.0, 0.2, 3.1, 11.8, zspec=1.1, usable="True", qual="C", sep=0.2),  # spec-z rescues
        _row(10, -70, 0, 0.40, 0.39, 0.41, 11.0, zspec=0.40, usable="True", qual="C", sep=0.1),  # (vi)
        _row(11, 70, 60, 1.5, 1.48, 1.52, 8.0),                                # (vii) faint
        _row(12, *pair[0], 1.2, 1.18, 1.22, 11.4),                             # two images of one galaxy ...
        _row(13, *pair[1], 1.2, 1.18, 1.22, 12.0),                             # ... this one kept (larger M*)
        _row(14, 50, 50, 1.0, 0.98, 1.02, 11.8, name="[XYZ2020] A370 4.1"),    # named system 4 (kept) ...
        _row(15, -60, 10, 1.0, 0.98, 1.02, 11.3, name="[XYZ2020] A370 4.2"),   # ... merged by the name only
        _row(16, 40, -80, 1.0, 0.98, 1.02, ""),                                # (i) no stellar mass
        _row(17, -20, 70, 2.0, 1.98, 2.02, 11.0, zspec=2.1, usable="True", qual="C", sep=0.9),  # spec-z too far
    ]                                                                          # away: its photo-z is used


def _write_csv(path, rows, header=None):
    header = header or list(PHOTOMETRY_COLUMNS)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for r in rows:
            w.writerow([r.get(h, "") for h in header])
    return path


def _write_mag(path, rows, models=("cats/v4/", "williams/v4/", "williams/v4/"), extra_first_line=False, cluster="abell370"):
    lines = []
    if extra_first_line:
        lines.append("id ra dec z_source old_mu cluster z_lens lens_model best med lo hi m000 m001")
    lines.append("id ra dec z_source old_mu cluster z_lens magnification_factor_best " + " ".join(models))
    for k, r in enumerate(rows):
        z = float(r["Z_BEST"]) if r["Z_BEST"] else 1.0
        vals = " ".join(("-999" if (k + j) % 5 == 0 else f"{1.2 + 0.1 * j:.2f}") for j in range(len(models)))
        lines.append(f"{r['IDENT']} {r['RA']} {r['DEC']} {max(z, 0.5):.4f} {cluster} 0.3750 {vals}")
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------------
# readers
# ---------------------------------------------------------------------------------------------
@pytest.mark.data
def test_release_files_read_as_declared(shared_data):
    for cl, n_phot, n_mag, n_models, n_notes in (("abell370", 2609, 1312, 22, 1), ("abell2744", 2766, 1304, 34, 2),
                                                 ("abells1063", 2274, 785, 21, 2)):
        ph, mg = pagul_files(cl, shared_data / "hff_pagul21")
        p = read_pagul_photometry(ph, cl)
        m = read_pagul_magnifications(mg, cl)
        check_pair(p, m)
        assert (len(p), len(m), len(m.models), len(m.notes)) == (n_phot, n_mag, n_models, n_notes)
        assert "old_mu" in m.notes[0] and all(not k.endswith("/") for k in m.models)
        assert np.all(np.isnan(m.mu["williams/v4"]) | (m.mu["williams/v4"] > 0))  # -999 became NaN
        assert p["SIMBAD_ZSPEC_USABLE_FOR_LENSING"].dtype == bool
    m = read_pagul_magnifications(pagul_files("abell370", shared_data / "hff_pagul21")[1])
    assert "bradac/v4.1#2" in m.models  # a repeated team/version kept apart, not overwritten
    assert m.mu["cats/v4"][0] == pytest.approx(1.43)  # first row, the 6th model column (README's order)


def test_photometry_errors_name_file_line_and_column(tmp_path):
    rows = _field_rows()
    p = _write_csv(tmp_path / "ok.csv", rows)
    assert len(read_pagul_photometry(p, "abell370")) == len(rows)
    # a UTF-8 byte-order mark (spreadsheets) is read
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert len(read_pagul_photometry(bom)) == len(rows)
    hdr = [h if h != "MASS_MED" else "MASS_MEDIAN" for h in PHOTOMETRY_COLUMNS]
    with pytest.raises(FileFormatError, match=r"renamed.csv:1: unknown column 'MASS_MEDIAN' \(did you mean 'MASS_MED'\?\)"):
        read_pagul_photometry(_write_csv(tmp_path / "renamed.csv", rows, hdr))
    hdr = [h for h in PHOTOMETRY_COLUMNS if h != "NBAND_USED"]
    with pytest.raises(FileFormatError, match=r"missing.csv:1: missing column\(s\) NBAND_USED"):
        read_pagul_photometry(_write_csv(tmp_path / "missing.csv", rows, hdr))
    bad = [dict(r) for r in rows]
    bad[3]["DEC"] = ""
    with pytest.raises(FileFormatError, match=r"nan.csv:5: column DEC: expected a position"):
        read_pagul_photometry(_write_csv(tmp_path / "nan.csv", bad))
    bad = [dict(r) for r in rows]
    bad[2]["Z_BEST"] = "0.8a"
    with pytest.raises(FileFormatError, match=r"text.csv:4: column Z_BEST: expected a number"):
        read_pagul_photometry(_write_csv(tmp_path / "text.csv", bad))
    with pytest.raises(FileFormatError, match=r"ok.csv: column FIELD: this is the A370clu file \(abell370\), not "
                                              r"abell2744"):
        read_pagul_photometry(p, "abell2744")
    bad = [dict(r) for r in rows]
    bad[5]["IDENT"] = bad[4]["IDENT"]
    with pytest.raises(FileFormatError, match=r"dup.csv:7: column IDENT: id 5 repeated"):
        read_pagul_photometry(_write_csv(tmp_path / "dup.csv", bad))


def test_magnification_file_quirks_and_errors(tmp_path):
    rows = _field_rows()
    phot = read_pagul_photometry(_write_csv(tmp_path / "p.csv", rows))
    m = read_pagul_magnifications(_write_mag(tmp_path / "m.cat", rows, extra_first_line=True), "abell370")
    assert m.models == ["cats/v4", "williams/v4", "williams/v4#2"] and len(m.notes) == 2
    assert np.isnan(m.mu["cats/v4"][0]) and m.mu["williams/v4"][0] == pytest.approx(1.3)
    check_pair(phot, m)
    with pytest.raises(FileFormatError, match=r"m.cat: column cluster: this file is of abell370, not abells1063"):
        read_pagul_magnifications(tmp_path / "m.cat", "abells1063")
    text = (tmp_path / "m.cat").read_text().splitlines()
    (tmp_path / "short.cat").write_text("\n".join(text[:4] + [text[4].rsplit(" ", 1)[0]] + text[5:]) + "\n")
    with pytest.raises(FileFormatError, match=r"short.cat:5: expected 9 fields like the other rows, got 8"):
        read_pagul_magnifications(tmp_path / "short.cat")
    (tmp_path / "neg.cat").write_text("\n".join(text[:3] + [text[3].replace("1.30", "-1.30", 1)] + text[4:]) + "\n")
    with pytest.raises(FileFormatError, match=r"neg.cat:4: column williams/v4: magnification -1.3 is neither"):
        read_pagul_magnifications(tmp_path / "neg.cat")
    other = [dict(r) for r in rows]
    other[0]["RA"] = f"{float(other[0]['RA']) + 0.01:.8f}"
    m2 = read_pagul_magnifications(_write_mag(tmp_path / "moved.cat", other))
    with pytest.raises(FileFormatError, match=r"moved.cat: id 1 lies 35.99\" from the photometry's position"):
        check_pair(phot, m2)
    assert m.column("williams/v4/") is m.mu["williams/v4"]
    with pytest.raises(InputError, match=r"no magnification column 'wiliams/v4' \(did you mean 'williams/v4'\?\)"):
        m.column("wiliams/v4")


def test_system_names():
    assert system_of_name("[DSB2018] A370  3.2.4") == "[DSB2018] A370 3"
    assert system_of_name("[KIS2018] AS1063 15.3") == "[KIS2018] AS1063 15"
    assert system_of_name("[IKO2015] 7.1") == "[IKO2015] 7"
    assert system_of_name("[BHF2019] A370   3252") == ""  # a plain number names no image
    assert system_of_name("SDSS J023952.33-013316.3") == "" and system_of_name("") == ""


# ---------------------------------------------------------------------------------------------
# selection
# ---------------------------------------------------------------------------------------------
def test_each_criterion_on_the_release_columns(tmp_path):
    phot = read_pagul_photometry(_write_csv(tmp_path / "p.csv", _field_rows()), "abell370")
    crit = SelectionCriteria.for_cluster("abell370", merge_kpc=5.0)
    lens = parse_lens_spec(SIS)
    res = select_candidates(pagul_candidates(phot, crit), lens, crit, cluster="abell370", lens_spec=SIS)
    assert [n for _, n in res.counts] == [17, 14, 13, 12, 10, 9, 8, 6, 4]
    kept = sorted(int(phot.ids[r]) for r in res.selected)
    assert kept == [1, 9, 13, 14]
    groups = {int(phot.ids[r]): sorted(int(phot.ids[g]) for g in grp) for r, grp in zip(res.selected, res.groups)}
    assert groups[13] == [12, 13] and groups[14] == [14, 15]
    i9 = int(np.nonzero(phot.ids == 9)[0][0])
    assert res.arrays["z"][i9] == 1.1 and res.sources[1].extra["catalogue"]["z_kind"] == "spec"
    i17 = int(np.nonzero(phot.ids == 17)[0][0])
    assert res.arrays["z"][i17] == 2.0  # the spec-z 0.9" away is not used; the photo-z is
    # (vii) and M* = M*_im / mu with mu = |point magnification| of the SIS at the image: 1/(1 - eff theta_E/theta)
    i1 = int(np.nonzero(phot.ids == 1)[0][0])
    eff = float(PLANCK15.lens_efficiency(0.375, 0.8))
    mu = 1 / (1 - eff * 20 / 30)
    assert res.arrays["mu_im"][i1] == pytest.approx(mu, rel=1e-6)
    s = mu * 10 ** float(MADDOX2015(11.0 - math.log10(mu))[0]) / (49.7 * float(PLANCK15.luminosity_distance_mpc(0.8)) ** 2)
    assert res.arrays["flux_pred_jyhz"][i1] == pytest.approx(s, rel=2e-6)  # mu is numerical to ~1e-7
    # stricter photometry removes more: the thresholds are read
    res2 = select_candidates(pagul_candidates(phot, crit, PagulCriteria(nband_min=11)), lens, crit)
    assert res2.counts[1][1] == 0


# ---------------------------------------------------------------------------------------------
# relations and the flux prediction
# ---------------------------------------------------------------------------------------------
@pytest.mark.data
def test_published_relations(shared_data):
    cal = read_calette2018(shared_data / "hi_scaling" / "calette2018_ltg.dat")
    m, s = (float(v) for v in cal(9.03125))
    assert m == pytest.approx(9.03125 - 0.151877) and s == pytest.approx(0.5 * (0.380546 + 0.662116))
    br = read_brown2017(shared_data / "hi_scaling" / "brown2017_all.dat", cal)
    assert float(br(10.1447)[0]) == pytest.approx(10.1447 - 0.763975)
    assert float(br(10.1447)[1]) == pytest.approx(float(cal(10.1447)[1])) and "borrowed" in br.scatter_note
    # held ratio beyond the table: M_HI proportional to M*
    assert float(cal(12.0)[0]) - float(cal(11.5)[0]) == pytest.approx(0.5)
    assert relation_by_name("maddox2015") is MADDOX2015 and not MADDOX2015.describe()["verified"]
    assert relation_by_name("brown2017", shared_data).name == "brown2017-all"
    with pytest.raises(InputError, match="expected maddox2015, calette2018, brown2017 or the path"):
        relation_by_name("madox")


def test_importance_weights_recover_the_prior():
    """Uniform draws reweighted to a prior: the weighted quantiles are the prior's, within Monte Carlo error."""
    rel = TabulatedRelation("flat", (8.0, 12.0), (-0.5, -0.5), (0.4, 0.4), source="test")
    lo, hi = proposal_for([rel], [10.0], 0.3)
    sd = math.hypot(0.4, 0.3)  # log M_HI ~ Normal(10 - 0.5, sqrt(0.4^2 + 0.3^2)) exactly for this relation
    assert (lo, hi) == (pytest.approx(9.5 - 3 * sd, abs=1e-3), pytest.approx(9.5 + 2.5 * sd, abs=1e-3))
    grid = np.linspace(6, 13, 2001)
    assert np.allclose(log_mhi_prior_density(grid, rel, 10.0, 0.3), stats.norm.pdf(grid, 9.5, sd), atol=1e-9)
    rng = hrandom.rng(1)
    y = rng.uniform(lo, hi, 20000)
    w, beyond = importance_weights(y, rel, 10.0, 0.3, lo, hi)
    want_beyond = stats.norm.cdf(-3) + stats.norm.sf(2.5)
    assert beyond == pytest.approx(want_beyond, rel=1e-3)
    q = weighted_quantiles(y, w, (0.16, 0.5, 0.84))
    # the truncated normal's quantiles; the MC error of a quantile is ~ sqrt(p(1-p)/ESS)/pdf ~ 0.006 dex here
    a, b = (lo - 9.5) / sd, (hi - 9.5) / sd
    exact = stats.truncnorm.ppf([0.16, 0.5, 0.84], a, b, loc=9.5, scale=sd)
    assert np.allclose(q, exact, atol=0.02)


def test_flux_prediction_pools_models():
    """Two models of constant mu (2 and 8), equal weights: the pooled flux median lies between, each model's
    median is its own mu times the prior's median mass."""
    rel = TabulatedRelation("flat", (8.0, 12.0), (-0.5, -0.5), (0.3, 0.3), source="test")
    rng = hrandom.rng(2)
    lo, hi = 8.0, 11.0
    z = 0.6
    c = 49.7 * float(PLANCK15.luminosity_distance_mpc(z)) ** 2
    draws = []
    for name, mu in (("a", 2.0), ("b", 8.0)):
        y = rng.uniform(lo, hi, 8000)
        draws.append(ModelDraws(name, y, np.full(y.size, mu), mu * 10**y / c, lo, hi, 10.0))
    # a third model whose field holds only log M_HI < 9.2 (a small map): ~84 % of the prior beyond it, left out
    y = rng.uniform(lo, 9.2, 8000)
    draws.append(ModelDraws("c", y, np.full(y.size, 50.0), 50.0 * 10**y / c, lo, 9.2, 10.0))
    p = predict_flux(draws, rel, 0.0, "flat")
    assert p.per_model["c"]["prior_beyond_support"] == pytest.approx(stats.norm.sf(-1.0), rel=1e-3)
    assert not p.per_model["c"]["used"] and p.per_model["a"]["used"] and p.per_model["b"]["used"]
    assert p.beyond_support == pytest.approx(0.0, abs=1e-6)
    assert p.per_model["a"]["mu_median"] == 2.0 and p.per_model["b"]["mu_median"] == 8.0
    for name, mu in (("a", 2.0), ("b", 8.0)):
        assert math.log10(p.per_model[name]["flux_jyhz_median"] * c / mu) == pytest.approx(9.5, abs=0.02)
    # the pooled flux's CDF at F is the mean of the two models' CDFs
    f50 = float(p.flux_q[1])
    cdf = 0.5 * sum(stats.norm.cdf(math.log10(f50 * c / mu), 9.5, 0.3) for mu in (2.0, 8.0))
    assert cdf == pytest.approx(0.5, abs=0.02)
    assert 0.3 * 8000 < p.ess < 8000


def test_best_hours_agrees_with_the_formula():
    h, band = best_hours(20.0, 0.5)
    want = min(observing_time_hours(20.0, 0.5, band=b).hours for b in ("l", "uhf"))
    assert band in ("l", "uhf") and h == pytest.approx(want)
    h, band = best_hours(20.0, 2.0)  # nu_obs = 473 MHz: below MeerKAT's UHF band
    assert math.isnan(h) and band == "none"
    h, band = best_hours(20.0, 2.0, sefd_jy=400.0)
    assert h == pytest.approx(observing_time_hours(20.0, 2.0, sefd_jy=400.0).hours) and band == "user SEFD"


# ---------------------------------------------------------------------------------------------
# the catalogue's magnifications recomputed (docs/survey.md)
# ---------------------------------------------------------------------------------------------
@pytest.mark.data
def test_point_magnifications_match_the_catalogue(shared_data):
    from hilens_infer.survey.checks import compare_point_magnifications

    for cl in ("abell370", "abell2744", "abells1063"):
        m = read_pagul_magnifications(pagul_files(cl, shared_data / "hff_pagul21")[1], cl)
        c = compare_point_magnifications(m, f"{cl}-williams-v4")
        # same maps, independent codes: 0.1 % at the median, 16-84 % inside +-1 % (measured 0.9933-1.0037)
        assert c.n > 500 and abs(c.median - 1) < 3e-3 and 0.985 < c.p16 and c.p84 < 1.015, c.line()
    m = read_pagul_magnifications(pagul_files("abells1063", shared_data / "hff_pagul21")[1])
    c = compare_point_magnifications(m, "abells1063-cats-gold")
    assert c.n > 500 and abs(c.median - 1) < 3e-3 and 0.985 < c.p16 and c.p84 < 1.015, c.line()


# ---------------------------------------------------------------------------------------------
# end to end
# ---------------------------------------------------------------------------------------------
def _targets(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_hilens_survey_end_to_end_resume_and_refusal(tmp_path, capsys):
    from hilens_infer.cli import main

    rows = _field_rows()
    cat = _write_csv(tmp_path / "photometry_cluster_a370.csv", rows)
    mag = _write_mag(tmp_path / "magnifications_a370.cat", rows)
    out = tmp_path / "survey"
    argv = ["survey", "--cluster", "abell370", "--catalogue", str(cat), "--magnifications", str(mag),
            "--lens", SIS, "--n", "300", "--chunk", "150", "--max-targets", "2", "--out", str(out),
            "--scheduler", "sync", "--quiet", "--compare", "maddox2015"]
    # the A370 file given as another cluster's: refused during planning, and nothing is written
    wrong = list(argv)
    wrong[wrong.index("--cluster") + 1] = "abell2744"
    assert main(wrong) == 2
    assert "this is the A370clu file (abell370), not abell2744" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())
    assert main(argv) == 0
    t = _targets(out / "targets.csv")
    assert [r["rank"] for r in t] == ["1", "2"]
    f = [float(r["flux_jyhz_median"]) for r in t]
    assert f == sorted(f, reverse=True)
    for r in t:
        assert float(r["flux_jyhz_lo68"]) < float(r["flux_jyhz_median"]) < float(r["flux_jyhz_hi68"])
        assert float(r["mu_hi_lo68"]) <= float(r["mu_hi_median"]) <= float(r["mu_hi_hi68"])
        # S = mu M_HI / (49.7 D_L^2): the median flux sits near mu_med 10^log_mhi_med / (49.7 D_L^2)
        s = float(r["mu_hi_median"]) * 10 ** float(r["log_mhi"]) / (
            49.7 * float(PLANCK15.luminosity_distance_mpc(float(r["z"]))) ** 2)
        assert float(r["flux_jyhz_median"]) == pytest.approx(s, rel=0.15)
        assert r["id"] in ("1", "9", "13", "14") and int(r["mu_cat_n_teams"]) >= 1
    import astropy.units as u
    from astropy.table import Table

    e = Table.read(out / "targets.ecsv")
    assert e["flux_jyhz_median"].unit == u.Jy * u.Hz and e["hours_5sigma"].unit == u.h and len(e) == 2
    counts = _targets(out / "counts.csv")
    assert counts[0]["step"] == "all" and counts[0]["n"] == str(len(rows))
    assert "Top ten per cluster" in (out / "report.md").read_text()
    n_chunks = len(list((out / "ensembles" / "abell370").glob("*.nc")))
    assert n_chunks == 4
    # a killed run: one chunk lost, the rerun recomputes exactly it and gives the same table
    victim = sorted((out / "ensembles" / "abell370").glob("*.nc"))[1]
    victim.unlink()
    assert main(argv + ["--emulators"]) == 0  # resuming may add the emulators
    assert victim.is_file() and _targets(out / "targets.csv") == t
    from hilens_infer.emulator import load_emulator

    emus = sorted((out / "emulators" / "abell370").glob("*.json"))
    assert len(emus) == 2 and {load_emulator(p).source for p in emus} == {r["name"] for r in t}
    # another survey into the same folder is refused, before any work
    capsys.readouterr()
    other = list(argv)
    other[other.index("--n") + 1] = "450"
    assert main(other) == 2
    assert "holds another survey (config differ" in capsys.readouterr().err
