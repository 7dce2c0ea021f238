"""The notebooks: stored without outputs, and they execute (quick sizes, HILENS_NB_QUICK=1) with nbclient."""
import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")

NB_DIR = Path(__file__).resolve().parents[2] / "notebooks"
NOTEBOOKS = ["01_quickstart.ipynb", "02_a370_great_arc.ipynb", "03_coverage_bias.ipynb", "04_lens_systematics.ipynb",
             "05_population.ipynb", "06_survey.ipynb", "07_line_profiles.ipynb"]


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_stored_without_outputs(name):
    nb = nbformat.read(NB_DIR / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, name
    for c in code:
        assert c.get("outputs", []) == [] and c.get("execution_count") is None, f"{name}: stored with outputs"
    assert "HILENS_NB_QUICK" in "".join(c.source for c in code)


def _output_text(nb) -> str:
    out = []
    for c in nb.cells:
        for o in c.get("outputs", []):
            out.append(o.get("text", "") if o.get("output_type") == "stream" else str(o.get("data", {}).get(
                "text/plain", "")))
    return "\n".join(out)


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_executes_quick(name, tmp_path, monkeypatch):
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("HILENS_NB_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NB_DIR / name, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NB_DIR)}})
    client.execute()
    text = _output_text(nb)
    if name.startswith(("02", "04", "06", "07")):
        from hilens_infer.paths import shared_data_dir

        need = {"02": "hff_lenstool/abell370/cats_v4/best.par",
                "04": "hff_williams_v4/hlsp_frontier_model_abell2744_williams_v4_x-arcsec-deflect.fits",
                "06": "hff_pagul21/photometry_cluster_a370.csv",
                "07": "hff_williams_v4/hlsp_frontier_model_abell370_williams_v4_x-arcsec-deflect.fits"}[name[:2]]
        if not (shared_data_dir() / need).is_file():
            assert "SKIPPING this notebook" in text
            if os.environ.get("HILENS_REQUIRE_DATA") == "1":
                pytest.fail(f"notebook {name[:2]} needs ../shared/data (HILENS_REQUIRE_DATA=1)")
            pytest.skip(f"shared data absent: notebook {name[:2]} skipped itself")
    if name.startswith("02"):
        assert "draws:" in text and "quadrature:" in text
    if name.startswith("04"):
        assert "image-set weights" in text and "max/min of the medians" in text and "width / equal" in text
    if name.startswith("06"):
        assert "targets ranked" in text and "top target" in text and "median ratio" in text
    if name.startswith("01"):
        assert "draws:" in text and "h for S/N = 5" in text
    if name.startswith("03"):
        assert "verdict:" in text and "SBC (quadrature" in text
    if name.startswith("07"):
        assert "intrinsic W50 =" in text and "line mu =" in text
    if name.startswith("05"):
        assert "population SBC:" in text and "w68 alpha" in text and "divergences:" in text
