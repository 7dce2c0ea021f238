"""Sources: TOML round trip, lookup by stem, stellar masses, orientation conventions, and the three
profiled targets' positions re-derived from the shared image catalogues and lens models."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from hilens_infer.errors import FileFormatError, FootprintError, InputError
from hilens_infer.lens.parametric import ParametricLens, parse_lens_spec
from hilens_infer.paths import BUILTIN_SOURCES
from hilens_infer.sources import (Source, SourceImage, derive_source_position, find_source_file, load_source,
                                  read_source, source_from_json, write_source)


def _profiled_targets_script():
    """tools/profiled_targets.py (a maintenance script, not part of the package), loaded as a module."""
    path = Path(__file__).resolve().parents[2] / "tools" / "profiled_targets.py"
    spec = importlib.util.spec_from_file_location("profiled_targets", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_TARGETS = _profiled_targets_script()
PROFILED_TARGETS, COMPARISON_TARGETS = _TARGETS.PROFILED_TARGETS, _TARGETS.COMPARISON_TARGETS
pa_from_source_paper = _TARGETS.pa_from_source_paper

SIS_SPEC = "sis:theta_e=20,ra=39.97134,dec=-1.58226,z=0.375"


def _sis(footprint=None):
    lens = parse_lens_spec(SIS_SPEC)
    if footprint is None:
        return lens
    return ParametricLens(lens.name, lens.frame, lens.z_lens, lens.components, footprint=footprint)


def test_round_trip_keeps_every_field(tmp_path):
    s = Source(name="x1", z=1.2, cluster="abell370", ra_deg=39.97, dec_deg=-1.58,
               images=(SourceImage("3.1", 39.971, -1.579), SourceImage("3.2", 39.969, -1.581)),
               position_meta={"lens_model": "m.par", "system": "3"}, log_mstar_image=10.3, log_mstar_image_err=0.1,
               mu_image=4.0, mu_image_err=0.5, inc_deg=60, inc_sigma_deg=4, pa_deg=200.0, pa_sigma_deg=3,
               notes="test", extra={"catalogue": {"id": 7}, "orientation": {"pa_published_deg": 130.0}})
    assert s.pa_deg == 20.0  # stored mod 180
    p = write_source(s, tmp_path / "x1.toml", header="a header\nline two")
    text = p.read_text()
    assert text.startswith("# a header\n# line two\n")
    back = read_source(p)
    assert back == s
    assert back.extra == s.extra and back.position_meta == s.position_meta
    assert source_from_json(s.to_json()) == s
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves nothing behind


def test_lookup_by_stem_and_search_path(tmp_path, monkeypatch):
    assert find_source_file("a370-great-arc") == BUILTIN_SOURCES / "a370-great-arc.toml"
    write_source(Source(name="mine", z=0.9, ra_deg=10.0, dec_deg=-5.0), tmp_path / "mine.toml")
    monkeypatch.setenv("HILENS_SOURCES", str(tmp_path))
    assert load_source("mine").name == "mine"
    assert load_source(str(tmp_path / "mine.toml")).z == 0.9
    with pytest.raises(InputError, match="no source named 'nope'.*available"):
        load_source("nope")
    with pytest.raises(InputError, match="does not exist"):
        load_source(str(tmp_path / "missing.toml"))


def test_bad_files_name_the_problem(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("name = 'b'\n")
    with pytest.raises(FileFormatError, match=r"bad.toml.*missing top-level key 'z'"):
        read_source(p)
    p.write_text("name = 'b'\nz = [\n")
    with pytest.raises(FileFormatError, match="not valid TOML"):
        read_source(p)
    p.write_text("name = 'b'\nz = 1.0\n[position]\nra_deg = 10.0\ndec_deg = 0\n[orientation]\ninc_deg = 95\n")
    with pytest.raises(FileFormatError, match=r"inc_deg must lie in \[0, 90\]"):
        read_source(p)
    p.write_text("name = 'b'\nz = 1.0\n")
    with pytest.raises(FileFormatError, match="needs a position"):
        read_source(p)
    with pytest.raises(InputError, match="no '__'"):
        Source(name="a__b", z=1.0, ra_deg=1.0, dec_deg=1.0)


_GOOD = "name = 'b'\nz = 1.0\n[position]\nra_deg = 10.0\ndec_deg = 0.0\n"


@pytest.mark.parametrize("text, pattern", [
    # a misspelt table is not ignored (it used to draw random inclinations)
    (_GOOD + "[orientaton]\ninc_deg = 80\n", r"bad.toml:6: unknown key 'orientaton' in the top level "
                                             r"\(did you mean 'orientation'\?\)"),
    # an unknown top-level key (it used to be carried along silently)
    ("name = 'b'\nredshift = 1.0\nz = 1.0\n[position]\nra_deg = 10.0\ndec_deg = 0.0\n",
     r"bad.toml:2: unknown key 'redshift' in the top level \(known keys: .*\bz\b"),
    # a misspelt key inside a table names the key and the nearest known one
    (_GOOD + "[stellar_mass]\nlog_mstar_imag = 10.0\nmu_image = 3.0\n",
     r"bad.toml:7: unknown key 'log_mstar_imag' in \[stellar_mass\] \(did you mean 'log_mstar_image'\?\)"),
    (_GOOD + "ra = 1.0\n", r"bad.toml:6: unknown key 'ra' in \[position\]"),
    (_GOOD + "[[images]]\nid = '1'\nra_deg = 10.0\ndec = 0.0\n", r"image 0: unknown key 'dec'.*'dec_deg'"),
    # types: a string or a boolean where a number belongs
    ("name = 'b'\nz = '1.0'\n[position]\nra_deg = 10.0\ndec_deg = 0.0\n", r"bad.toml:2: z must be a number"),
    (_GOOD + "[orientation]\ninc_deg = true\n", r"\[orientation\] inc_deg must be a number, got True"),
    (_GOOD + "[orientation]\ninc_sigma_deg = 5.0\n", r"inc_sigma_deg given without inc_deg"),
    ("name = 'b'\nz = 1.0\nposition = 3\n", r"position must be a table"),
])
def test_unknown_keys_and_wrong_types_are_errors(tmp_path, text, pattern):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(FileFormatError, match=pattern):
        read_source(p)


def test_every_shipped_source_file_passes_the_strict_reader():
    for path in sorted(BUILTIN_SOURCES.glob("*.toml")):
        s = read_source(path)
        assert read_source(path) == s and s.path == str(path)


def test_intrinsic_stellar_mass_and_its_uncertainty():
    s = Source(name="m", z=1.0, ra_deg=1.0, dec_deg=1.0, log_mstar_image=10.5, log_mstar_image_err=0.1,
               mu_image=10.0, mu_image_err=2.0)
    m, sd = s.intrinsic_log_mstar()
    assert m == pytest.approx(9.5)
    # first-order propagation: sqrt(0.1^2 + (2 / (10 ln 10))^2)
    assert sd == pytest.approx(math.hypot(0.1, 0.2 / math.log(10)))
    with pytest.raises(InputError, match="log_mstar_image and mu_image not known"):
        Source(name="n", z=1.0, ra_deg=1.0, dec_deg=1.0).intrinsic_log_mstar()
    assert Source(name="n", z=1.0, ra_deg=1.0, dec_deg=1.0).with_stellar_mass(10.0, 0.1, 2.0).has_stellar_mass


def test_published_pa_conversion():
    # major axis at 180 - P deg counter-clockwise from West = 90 - P deg East of North
    assert pa_from_source_paper(130.0) == pytest.approx(140.0)
    assert pa_from_source_paper(175.0) == pytest.approx(95.0)
    assert pa_from_source_paper(90.0) == pytest.approx(0.0)  # 90 deg CCW from West = North
    assert pa_from_source_paper(0.0) == pytest.approx(90.0)  # 180 deg CCW from West = East
    arc = load_source("a370-great-arc")
    assert (arc.inc_deg, arc.inc_sigma_deg, arc.pa_deg, arc.pa_sigma_deg) == (75.0, 5.0, 140.0, 5.0)
    assert arc.extra["orientation"]["pa_published_deg"] == 130.0
    assert "180 - PA" in arc.extra["orientation"]["pa_published_convention"]
    tri = load_source("a370-triple-z1.06")
    assert (tri.inc_deg, tri.inc_sigma_deg, tri.pa_deg, tri.pa_sigma_deg) == (70.0, 8.0, 95.0, 10.0)
    s1063 = load_source("as1063-triple-z1.43")
    assert s1063.inc_deg is None and s1063.pa_deg is None and s1063.z == 1.428
    for s in (arc, tri, s1063):  # stellar masses are not known from our files: explicit inputs
        assert not s.has_stellar_mass and "unknown" in s.extra["stellar_mass"]["status"]


def test_source_offsets_modes_and_errors():
    lens = _sis()
    s = Source(name="t", z=1.0, ra_deg=39.9710, dec_deg=-1.5790,
               images=(SourceImage("1", 39.9712, -1.5780),))
    x_st, y_st = s.source_offsets(lens, use="stored")
    x0, y0 = lens.frame.to_offsets(39.9710, -1.5790)
    assert (x_st, y_st) == pytest.approx((float(x0), float(y0)), abs=1e-9)
    # auto with images: the traced image (SIS: beta = theta - theta_E * eff * theta_hat)
    xa, ya = s.source_offsets(lens)
    tx, ty = (float(v) for v in lens.frame.to_offsets(39.9712, -1.5780))
    bx, by = lens.source_positions(tx, ty, 1.0)
    assert (xa, ya) == pytest.approx((float(bx), float(by)), abs=1e-9)
    with pytest.raises(InputError, match="must be larger than the lens redshift"):
        Source(name="fg", z=0.2, ra_deg=39.97, dec_deg=-1.58).source_offsets(lens)
    boxed = _sis(footprint=(-30.0, 30.0, -30.0, 30.0))
    far = Source(name="far", z=1.0, ra_deg=39.97134 + 60 / 3600, dec_deg=-1.58226)
    with pytest.raises(FootprintError, match="far.*outside the footprint"):
        far.source_offsets(boxed)
    with pytest.raises(FootprintError, match="outside the footprint"):
        Source(name="fi", z=1.0, images=(SourceImage("1", 39.97134, -1.58226 + 45 / 3600),)).source_offsets(boxed)


def test_derive_source_position_on_an_analytic_lens(tmp_path):
    # a two-image catalogue of an SIS: both images map back to the same source
    lens = _sis()
    bx, by = 3.0, 4.0
    from hilens_infer.raytrace import find_images

    ims = find_images(lens, bx, by, 1.0, pixel_arcsec=0.5, region=(-40, 40, -40, 40))
    assert ims.shape[0] == 2
    ra, dec = lens.frame.to_radec(ims[:, 0], ims[:, 1])
    cat = tmp_path / "mul.cat"
    cat.write_text("".join(f"7.{i + 1} {r:.10f} {d:.10f} 0.5 0.5 0 1.0 25\n" for i, (r, d) in enumerate(zip(ra, dec)))
                   + "#7.3 39.97 -1.58 0.5 0.5 0 1.0 25\n")
    pos = derive_source_position(lens, str(cat), "7", 1.0)
    assert pos.image_ids == ("7.1", "7.2")
    assert (pos.x_arcsec, pos.y_arcsec) == pytest.approx((bx, by), abs=1e-5)
    assert pos.rms_arcsec < 1e-5
    one = derive_source_position(lens, str(cat), "7", 1.0, image_ids=["7.2"])
    assert one.image_ids == ("7.2",)
    with pytest.raises(InputError, match="system '9' is not in"):
        derive_source_position(lens, str(cat), "9", 1.0)
    with pytest.raises(InputError, match="7.3 are not"):
        derive_source_position(lens, str(cat), "7", 1.0, image_ids=["7.3"])


@pytest.fixture(scope="module")
def target_models(shared_data):
    from hilens_infer.lens.registry import load_lens

    return {t["model"]: load_lens(str(shared_data / t["model"])) for t in PROFILED_TARGETS + COMPARISON_TARGETS}


@pytest.mark.data
@pytest.mark.parametrize("target", PROFILED_TARGETS + COMPARISON_TARGETS,
                         ids=[t["name"] for t in PROFILED_TARGETS + COMPARISON_TARGETS])
def test_profiled_target_files_match_the_derivation(target, shared_data, target_models):
    """The RA/Dec in models/sources/*.toml is what derive_source_position gives from the shared data."""
    src = load_source(target["name"])
    assert src.position_meta["lens_model"] == target["model"]
    assert src.position_meta["catalogue"] == target["catalogue"]
    assert src.position_meta["system"] == target["system"] and src.z == target["z"]
    lens = target_models[target["model"]]
    pos = derive_source_position(lens, str(shared_data / target["catalogue"]), target["system"], target["z"])
    assert tuple(im.id for im in src.images) == pos.image_ids
    assert np.allclose([[im.ra_deg, im.dec_deg] for im in src.images], pos.image_radec, atol=1e-12)
    # the stored position agrees with the derivation within 1e-3 arcsec
    x_file, y_file = lens.frame.to_offsets(src.ra_deg, src.dec_deg)
    assert math.hypot(float(x_file) - pos.x_arcsec, float(y_file) - pos.y_arcsec) < 1e-3
    # and simulations (auto mode) re-derive it from the images through the model
    xa, ya = src.source_offsets(lens)
    assert math.hypot(xa - pos.x_arcsec, ya - pos.y_arcsec) < 1e-9
    assert pos.rms_arcsec < 1.0  # the images agree in the source plane (Lenstool rmss ~ 0.1-0.7")
