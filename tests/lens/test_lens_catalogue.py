"""The lens catalogue: one descriptor per team's model in models/lenses, @CLUSTER, `hilens lens list`."""
import json
import shutil

import numpy as np
import pytest

from hilens_infer.errors import FileFormatError, InputError
from hilens_infer.lens.registry import (REPO_LENSES, builtin_lenses, expand_lens_specs, lens_catalogue,
                                        lens_descriptor_record, load_lens, read_lens_descriptor)

#: the real models (name -> (cluster, kind, z_lens)); z_lens as the .par files have it (Williams: the HFF z)
REAL = {
    "abell370-cats-v4": ("abell370", "lenstool", 0.375),
    "abell370-williams-v4": ("abell370", "deflection-map", 0.375),
    "abell2744-cats": ("abell2744", "lenstool", 0.308),
    "abell2744-williams-v4": ("abell2744", "deflection-map", 0.308),
    "abells1063-cats-gold": ("abells1063", "lenstool", 0.3475),
    "abells1063-cats-silver": ("abells1063", "lenstool", 0.3475),
    "abells1063-bergamini2019": ("abells1063", "lenstool", 0.348),
    "abells1063-caminha2016": ("abells1063", "lenstool", 0.348),
    "abells1063-williams-v4": ("abells1063", "deflection-map", 0.348),
}
#: '#Chi2pos' of each best.par header
CHI2POS = {"abell370-cats-v4": 617.818164, "abell2744-cats": 150.084066, "abells1063-cats-gold": 48.851984,
           "abells1063-cats-silver": 66.691125, "abells1063-bergamini2019": 69.899452,
           "abells1063-caminha2016": 36.992788}

GOOD = """name = "mine"
cluster = "abells1063"
z_lens = 0.3475
team = "cats"
method = "parametric"
lenstool = "{par}"
"""


def test_every_descriptor_parses_with_its_catalogue_fields():
    names = builtin_lenses()
    assert set(REAL) <= set(names)
    for d in lens_catalogue():
        assert d.name == (REPO_LENSES / f"{d.name}.toml").stem  # the file is named after the model
    for name, (cluster, kind, z) in REAL.items():
        d = read_lens_descriptor(REPO_LENSES / f"{name}.toml")
        assert (d.cluster, d.kind, d.z_lens) == (cluster, kind, z)
        assert name.startswith(f"{d.cluster}-{d.team}")
        assert d.method == ("free-form" if d.team == "williams" else "parametric")
        assert d.version and d.reference and d.description
        assert d.validation.get("chi2_pos_header") == CHI2POS.get(name)
        assert ("images" in d.files) == (d.team != "williams")


def test_every_data_file_exists_and_the_headers_agree(shared_data, monkeypatch):
    monkeypatch.setenv("HILENS_SHARED_DATA", str(shared_data))
    for name in REAL:
        d = read_lens_descriptor(REPO_LENSES / f"{name}.toml")
        assert d.missing_files() == [], name
        for key in d.files:
            assert d.require(key).is_relative_to(shared_data)
        if d.kind == "lenstool":
            head = d.require("lenstool").read_text().splitlines()[:6]
            chi2 = next(float(s.split(":")[1]) for s in head if s.startswith("#Chi2pos"))
            assert chi2 == pytest.approx(d.validation["chi2_pos_header"], abs=1e-6)
            assert any(f"(dof={d.validation['dof_header']})" in s for s in head)


def test_misspelt_key_names_the_nearest_key(tmp_path):
    p = tmp_path / "typo.toml"
    p.write_text(GOOD.format(par="x/best.par") + 'refrence = "A&A"\n')
    with pytest.raises(FileFormatError, match=r"typo.toml:7: unknown key 'refrence'.*did you mean 'reference'"):
        read_lens_descriptor(p)
    p.write_text(GOOD.format(par="x/best.par") + "[validation]\nchi2_pos = 3.0\n")
    with pytest.raises(FileFormatError, match=r"unknown key 'chi2_pos' in \[validation\].*chi2_pos_header"):
        read_lens_descriptor(p)
    p.write_text(GOOD.format(par="x/best.par").replace('"parametric"', '"freeform"'))
    with pytest.raises(FileFormatError, match=r"method must be one of parametric, free-form.*'free-form'"):
        read_lens_descriptor(p)
    p.write_text(GOOD.format(par="x/best.par") + 'spec = "sis:theta_e=10"\n')
    with pytest.raises(FileFormatError, match="exactly one of spec, lenstool"):
        read_lens_descriptor(p)
    p.write_text(GOOD.format(par="x/best.par").replace("lenstool =", "deflection_x ="))
    with pytest.raises(FileFormatError, match="deflection_x needs deflection_y"):
        read_lens_descriptor(p)


def test_missing_data_file_names_the_file_and_the_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("HILENS_SHARED_DATA", str(tmp_path / "nowhere"))
    p = tmp_path / "gone.toml"
    p.write_text(GOOD.format(par="hff_lenstool/abells1063/cats_gold/best.par"))
    with pytest.raises(FileFormatError, match=r"gone.toml:6: lenstool = 'hff_lenstool/abells1063/cats_gold/"
                                              r"best.par'.*nowhere.*does not exist.*HILENS_SHARED_DATA"):
        load_lens(str(p))
    # a built-in descriptor the same
    with pytest.raises(FileFormatError, match=r"abells1063-williams-v4.toml:\d+: deflection_x = .*HILENS_SHARED_DATA"):
        load_lens("abells1063-williams-v4")


def test_at_cluster_expands_to_every_model_of_the_cluster():
    s1063 = ["abells1063-bergamini2019", "abells1063-caminha2016", "abells1063-cats-gold",
             "abells1063-cats-silver", "abells1063-williams-v4"]
    assert expand_lens_specs(["@abells1063"]) == s1063
    assert expand_lens_specs(["demo-cluster", "@abell370", "x.par#2"]) == [
        "demo-cluster", "abell370-cats-v4", "abell370-williams-v4", "x.par#2"]
    with pytest.raises(InputError, match=r"'abel370'.*did you mean 'abell370'.*known clusters: @abell2744, "
                                         r"@abell370, @abells1063"):
        expand_lens_specs(["@abel370"])
    with pytest.raises(InputError, match="several"):
        load_lens("@abells1063")
    with pytest.raises(InputError, match="did you mean 'abell370-cats-v4'"):
        load_lens("abell370-cats-v3")


def test_descriptor_names_load_the_models_with_their_record(shared_data, monkeypatch):
    from hilens_infer.lens.deflection_map import DeflectionMapLens
    from hilens_infer.lens.lenstool import LenstoolModel, read_lenstool

    monkeypatch.setenv("HILENS_SHARED_DATA", str(shared_data))
    w = load_lens("abells1063-williams-v4")
    assert isinstance(w, DeflectionMapLens) and w.z_lens == pytest.approx(0.348)
    assert w.name == "abells1063-williams-v4"
    rec = lens_descriptor_record(w)
    assert (rec["team"], rec["method"], rec["version"], rec["cluster"]) == ("williams", "free-form", "v4",
                                                                            "abells1063")
    assert lens_descriptor_record(w.with_frame(w.frame)) == rec  # survives a change of frame
    with pytest.raises(InputError, match="disagrees"):
        load_lens("abells1063-williams-v4", z_lens=0.4)

    g = load_lens("abells1063-cats-gold")
    direct = read_lenstool(shared_data / "hff_lenstool/abells1063/cats_gold/best.par")
    assert isinstance(g, LenstoolModel) and g.z_lens == pytest.approx(0.3475)
    x, y = np.array([3.0, -20.0]), np.array([5.0, 12.0])
    np.testing.assert_array_equal(np.asarray(g.deflection_arcsec(x, y)), np.asarray(direct.deflection_arcsec(x, y)))
    rec = lens_descriptor_record(g)
    assert rec["reference"] and rec["validation"]["chi2_pos_header"] == CHI2POS["abells1063-cats-gold"]
    assert g.metadata["team"] == "cats"

    r1 = load_lens("abells1063-cats-gold#1")
    d1 = direct.realisation(1)
    assert r1.name == "abells1063-cats-gold#1" and r1.metadata["realisation"]["index"] == 1
    assert lens_descriptor_record(r1)["name"] == "abells1063-cats-gold"
    np.testing.assert_array_equal(np.asarray(r1.deflection_arcsec(x, y)), np.asarray(d1.deflection_arcsec(x, y)))
    with pytest.raises(InputError, match="no MCMC samples"):
        load_lens("abells1063-caminha2016#1")
    with pytest.raises(InputError, match="no MCMC realisations"):
        load_lens("abells1063-williams-v4#1")


def test_lenstool_descriptor_z_lens_must_match_the_par_file(shared_data, tmp_path, monkeypatch):
    monkeypatch.setenv("HILENS_SHARED_DATA", str(shared_data))
    p = tmp_path / "wrongz.toml"
    p.write_text(GOOD.format(par="hff_lenstool/abells1063/cats_gold/best.par").replace("0.3475", "0.348"))
    with pytest.raises(FileFormatError, match=r"wrongz.toml:3: z_lens = 0.348 but the Lenstool model"):
        load_lens(str(p))


def test_realisations_file_elsewhere_is_attached(shared_data, tmp_path, monkeypatch):
    src = shared_data / "hff_lenstool/abells1063/cats_gold"
    for f in ("best.par", "bestopt.par", "ref_potential_w_clumpNE.cat"):
        shutil.copy(src / f, tmp_path / f)
    (tmp_path / "chains").mkdir()
    shutil.copy(src / "bayes.dat", tmp_path / "chains" / "bayes.dat")   # bestopt.par stays beside best.par
    monkeypatch.setenv("HILENS_SHARED_DATA", str(tmp_path))
    p = tmp_path / "moved.toml"
    p.write_text(GOOD.format(par="best.par") + 'realisations = "chains/bayes.dat"\n')
    m = load_lens(f"{p}#1")
    assert m.metadata["realisation"]["file"] == str(tmp_path / "chains" / "bayes.dat")


def test_cli_lens_list_json_lists_all_nine(shared_data, monkeypatch, capsys):
    from hilens_infer.cli import main

    monkeypatch.setenv("HILENS_SHARED_DATA", str(shared_data))
    assert main(["lens", "list", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(REAL) <= set(rows)
    for name, (cluster, _, z) in REAL.items():
        r = rows[name]
        assert (r["cluster"], r["z_lens"], r["files_present"]) == (cluster, z, True)
    assert rows["abells1063-cats-silver"]["n_realisations"] == 1010
    assert rows["abells1063-caminha2016"]["n_realisations"] is None
    assert rows["abell370-cats-v4"]["validation"]["chi2_pos_header"] == CHI2POS["abell370-cats-v4"]

    assert main(["lens", "list", "--cluster", "abell2744"]) == 0
    out = capsys.readouterr().out
    assert "abell2744-cats" in out and "abell2744-williams-v4" in out and "abell370" not in out.split("\n", 1)[1]
    assert "chi2_pos_header 150.084" in out
    assert main(["lens", "list", "--cluster", "abel2744"]) == 2
    assert "known clusters" in capsys.readouterr().err


def test_cli_lens_list_says_when_files_are_missing(tmp_path, monkeypatch, capsys):
    from hilens_infer.cli import main

    monkeypatch.setenv("HILENS_SHARED_DATA", str(tmp_path))
    assert main(["lens", "list", "--cluster", "abell370"]) == 0
    out = capsys.readouterr().out
    assert "NO: lenstool" in out and str(tmp_path) in out


def test_cli_commands_with_several_lenses_expand_at_cluster(monkeypatch, tmp_path):
    """``--lens @CLUSTER`` reaches campaign and systematics expanded (the runners are stubbed)."""
    import hilens_infer.workflows.simulate as campaign
    import hilens_infer.workflows.systematics as systematics
    from hilens_infer.cli import main

    seen = {}

    class Stop(Exception):
        pass

    def stub(name):
        def f(*a, **k):
            seen[name] = list(a[1])
            raise Stop
        return f

    monkeypatch.setattr(campaign, "run_campaign", stub("campaign"))
    monkeypatch.setattr(systematics, "compare_lens_models", stub("systematics"))
    for argv in (["campaign", "demo-source", "--lens", "@abell370", "--out", str(tmp_path / "o1")],
                 ["systematics", "demo-source", "--lens", "@abell370", "demo-cluster", "--image-weights", "none",
                  "--out", str(tmp_path / "o2")]):
        with pytest.raises(Stop):
            main(argv)
    assert seen == {"campaign": ["abell370-cats-v4", "abell370-williams-v4"],
                    "systematics": ["abell370-cats-v4", "abell370-williams-v4", "demo-cluster"]}
    assert main(["simulate", "demo-source", "--lens", "@abell370", "--out", str(tmp_path / "o3")]) == 2


def test_simulation_labels_of_descriptor_names():
    from hilens_infer.simulate import lens_label, lens_tag

    assert lens_label("abell370-cats-v4#3") == "abell370-cats-v4"
    assert lens_tag("abell370-cats-v4#3").startswith("abell370-cats-v4-")
    assert lens_tag("abell370-cats-v4#3") != lens_tag("abell370-cats-v4")


def test_cli_lens_info_takes_a_descriptor_name(shared_data, monkeypatch, capsys):
    from hilens_infer.cli import main

    monkeypatch.setenv("HILENS_SHARED_DATA", str(shared_data))
    assert main(["lens", "info", "abells1063-caminha2016", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["name"] == "abells1063-caminha2016" and d["z_lens"] == pytest.approx(0.348)
    assert d["lens_descriptor"]["reference"].startswith("Caminha et al. 2016, A&A 587, A80")
