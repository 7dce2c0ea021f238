"""Sources: the galaxies whose HI is simulated, their source-plane positions, and their selection.

* ``record``: :class:`Source` and :class:`SourceImage`, the strict TOML reader and writer
  (:func:`read_source`, :func:`write_source`, :func:`load_source` by path or stem).
* ``positions``: :func:`trace_to_source_plane`, :func:`check_in_footprint` and
  :func:`derive_source_position` (a multiple-image system's source position).
* ``selection``: the source selection (i)-(vii) and multiple-image merging from the HFF-DeepSpace
  catalogues or any catalogue's :class:`Candidates` (:func:`select_candidates`).

Each name is imported from here (``from hilens_infer.sources import Source, load_source``).
"""
from .positions import DerivedPosition, check_in_footprint, derive_source_position, trace_to_source_plane
from .record import (Source, SourceImage, find_source_file, load_source, read_source, source_from_dict,
                     source_from_json, write_source)
from .selection import (CLUSTER_REDSHIFTS, REQUIRED_COLUMNS, Candidates, HFFCatalogue, SelectionCriteria,
                        SelectionResult, format_counts, hffds_candidates, model_magnification, read_hffds, read_table,
                        select_candidates, select_sources, write_selected)

__all__ = [
    "SourceImage", "Source", "read_source", "source_from_dict", "source_from_json", "write_source", "load_source",
    "find_source_file",
    "DerivedPosition", "derive_source_position", "trace_to_source_plane", "check_in_footprint",
    "CLUSTER_REDSHIFTS", "REQUIRED_COLUMNS", "read_table", "HFFCatalogue", "read_hffds", "SelectionCriteria",
    "SelectionResult", "Candidates", "hffds_candidates", "select_sources", "select_candidates",
    "model_magnification", "write_selected", "format_counts",
]
