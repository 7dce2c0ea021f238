"""``hilens catalog select`` as one call: :func:`select_to_dir` reads one HFF-DeepSpace field, applies the selection
criteria behind a lens model and writes the kept galaxies as Source files."""
from __future__ import annotations

from ..sources import SelectionCriteria, SelectionResult, read_hffds, select_sources, write_selected
from ..lens.registry import load_lens

__all__ = ["select_to_dir"]


def select_to_dir(cat_path, criteria: SelectionCriteria, lens_spec: str, out_dir, *, cluster: str = "",
                  z_lens: float | None = None, zout_path=None, fout_path=None,
                  image_catalogue=None) -> tuple[SelectionResult, list]:
    """Criteria (i)-(vii) (:func:`hilens_infer.sources.select_sources`) on the catalogue ``cat_path`` (with its
    EAZY ``zout_path`` and FAST ``fout_path``, default beside it) behind ``lens_spec`` (``z_lens`` for analytic
    specs and maps); the kept galaxies written as Source TOML files into ``out_dir``. ``image_catalogue``: a
    literature multiple-image catalogue (Lenstool ``mul_*.cat``). Returns (the selection, the paths written)."""
    cat = read_hffds(cat_path, zout_path, fout_path)
    lens = load_lens(lens_spec, z_lens)
    res = select_sources(cat, lens, criteria, cluster=cluster, lens_spec=lens_spec, image_catalogue=image_catalogue)
    return res, write_selected(res, out_dir)
