"""Lens loading from user strings: built-in descriptors, TOML files, analytic specs, errors."""
import pytest

from hilens_infer.errors import FileFormatError, InputError
from hilens_infer.lens.parametric import ParametricLens
from hilens_infer.lens.registry import builtin_lenses, load_lens


def test_builtin_demo_cluster_loads_with_metadata():
    assert "demo-cluster" in builtin_lenses()
    lens = load_lens("demo-cluster")
    assert isinstance(lens, ParametricLens)
    assert lens.z_lens == pytest.approx(0.375)
    assert lens.meta["team"] == "hilens"
    # its frame is Abell 370's reference point (the first component's RA/Dec)
    assert lens.frame.ra0_deg == pytest.approx(39.97134)


def test_toml_descriptor_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nspec = "sis:theta_e=10"\n')
    with pytest.raises(FileFormatError, match="bad.toml.*z_lens"):
        load_lens(str(bad))
    broken = tmp_path / "broken.toml"
    broken.write_text("name = \n")
    with pytest.raises(FileFormatError, match="broken.toml"):
        load_lens(str(broken))


def test_spec_and_maps_need_what_they_need(tmp_path):
    with pytest.raises(InputError, match="empty"):
        load_lens("  ")
    with pytest.raises(InputError, match="z-lens"):
        load_lens(f"{tmp_path}/x.fits,{tmp_path}/y.fits")
    lens = load_lens("sis:theta_e=20,ra=10,dec=-30", z_lens=0.3)
    assert lens.z_lens == pytest.approx(0.3)
