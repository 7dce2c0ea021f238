"""Derive and write the profiled targets' source files (hilens_infer/data/sources, ``models/sources`` in a checkout).

Each target's source-plane position is the mean of the ray-traced centroids of its images
(:func:`hilens_infer.sources.derive_source_position`) through the lens model named in the table below, on the
shared data (``HILENS_SHARED_DATA``). Run from the repository::

    python tools/profiled_targets.py [OUT_DIR]

``tests/sources/test_sources.py`` checks the shipped files against this derivation.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hilens_infer.cosmology import Cosmology, default_cosmology  # noqa: E402
from hilens_infer.paths import BUILTIN_SOURCES, shared_data_dir  # noqa: E402
from hilens_infer.sources import Source, SourceImage, derive_source_position, write_source  # noqa: E402


def pa_from_source_paper(pa_published_deg: float) -> float:
    """PA East of North [deg, mod 180] from the source paper's simulation-code angle.

    That code puts the disk major axis at (180 - P) deg counter-clockwise from West; North lies
    90 deg and East 180 deg counter-clockwise from West, so PA_EoN = (180 - P) - 90 = 90 - P (mod 180).
    """
    return (90.0 - float(pa_published_deg)) % 180.0


_PA_CONVENTION = ("the source paper's simulation code puts the disk major axis at 180 - PA deg counter-clockwise "
                  "from West; East of North this is PA_EoN = 90 - PA_published (mod 180)")

#: the three profiled targets: how their files are derived (paths relative to the shared data)
PROFILED_TARGETS = (
    {"name": "a370-great-arc", "cluster": "abell370", "z": 0.725, "system": "2",
     "model": "hff_lenstool/abell370/cats_v4/best.par",
     "catalogue": "hff_lenstool/abell370/cats_v4/mul_a370_specMosaic.cat",
     "inc_deg": 75.0, "inc_sigma_deg": 5.0, "pa_published_deg": 130.0, "pa_sigma_deg": 5.0,
     "notes": "The Great Arc of Abell 370 (system 2, z = 0.725, five images)."},
    {"name": "a370-triple-z1.06", "cluster": "abell370", "z": 1.0633, "system": "6",
     "model": "hff_lenstool/abell370/cats_v4/best.par",
     "catalogue": "hff_lenstool/abell370/cats_v4/mul_a370_specMosaic.cat",
     "inc_deg": 70.0, "inc_sigma_deg": 8.0, "pa_published_deg": 175.0, "pa_sigma_deg": 10.0,
     "notes": "Abell 370 system 6, a triple image at z = 1.0633 (catalogue redshift)."},
    {"name": "as1063-triple-z1.43", "cluster": "abells1063", "z": 1.428, "system": "6",
     "model": "hff_lenstool/abells1063/cats_gold/best.par",
     "catalogue": "hff_lenstool/abells1063/cats_gold/mul_gold.cat",
     "notes": "Abell S1063 system 6 of the gold catalogue, a triple image at z = 1.428; free orientation."},
)

#: further derived sources (same derivation, written by :func:`write_profiled_targets` too): lens-model comparisons
COMPARISON_TARGETS = (
    {"name": "a2744-triple-z1.69", "cluster": "abell2744", "z": 1.688, "system": "1",
     "model": "hff_lenstool/abell2744/cats/best.par",
     "catalogue": "hff_lenstool/abell2744/cats/img_mul_constraints.cat",
     "notes": "Abell 2744 system 1 of the CATS constraints, a triple image at z = 1.688; free orientation. "
              "Used to compare the best model with its bayestot.dat MCMC realisations (hilens systematics)."},
)


def _target_source(t: dict, data: Path, cosmology: Cosmology | None = None) -> Source:
    pos = derive_source_position(str(data / t["model"]), str(data / t["catalogue"]), t["system"], t["z"],
                                 cosmology=cosmology)
    meta = {"lens_model": t["model"], "catalogue": t["catalogue"], "system": t["system"],
            "z_traced": float(t["z"]), "cosmology": (cosmology or default_cosmology()).name,
            "method": "mean of the ray-traced image centroids (lens equation through lens_model)",
            "x_arcsec": pos.x_arcsec, "y_arcsec": pos.y_arcsec, "rms_arcsec": pos.rms_arcsec}
    extra: dict = {}
    kw: dict = {}
    if "inc_deg" in t:
        kw.update(inc_deg=t["inc_deg"], inc_sigma_deg=t["inc_sigma_deg"])
    if "pa_published_deg" in t:
        kw.update(pa_deg=pa_from_source_paper(t["pa_published_deg"]), pa_sigma_deg=t["pa_sigma_deg"])
        extra["orientation"] = {"pa_convention": "East of North",
                                "pa_published_deg": float(t["pa_published_deg"]),
                                "pa_published_convention": _PA_CONVENTION}
    extra["stellar_mass"] = {"status": "unknown: no file we have gives M*_im or mu_im for this source; give "
                                       "log_mstar_image (+ _err) and mu_image (+ _err) here or as inputs"}
    images = tuple(SourceImage(i, float(r), float(d)) for i, (r, d) in zip(pos.image_ids, pos.image_radec))
    return Source(name=t["name"], z=t["z"], cluster=t["cluster"], ra_deg=pos.ra_deg, dec_deg=pos.dec_deg,
                  images=images, position_meta=meta, notes=t["notes"], extra=extra, **kw)


def write_profiled_targets(out_dir: str | os.PathLike = BUILTIN_SOURCES, data_dir: str | os.PathLike | None = None,
                           cosmology: Cosmology | None = None) -> list[Path]:
    """Derive and write the profiled targets' TOML files (:data:`PROFILED_TARGETS`, then
    :data:`COMPARISON_TARGETS`) into ``out_dir``.

    Positions come from :func:`derive_source_position` on the shared data (``data_dir``, default
    :func:`~hilens_infer.paths.shared_data_dir`); run ``python tools/profiled_targets.py [OUT_DIR]`` to regenerate them.
    """
    data = Path(data_dir) if data_dir else shared_data_dir()
    out = []
    for t in PROFILED_TARGETS + COMPARISON_TARGETS:
        src = _target_source(t, data, cosmology)
        header = (f"{src.name}: generated by tools/profiled_targets.py from the shared data.\n"
                  f"Source position = mean of the ray-traced centroids of images "
                  f"{', '.join(im.id for im in src.images)}"
                  f"\nof system {t['system']} ({t['catalogue']}) through {t['model']} at z = {t['z']} (Planck 2015 "
                  f"distance ratios).")
        if "pa_published_deg" in t:
            header += (f"\nOrientation: published PA {t['pa_published_deg']:g} deg in the source paper's code "
                       f"convention (major axis at 180 - PA deg\ncounter-clockwise from West) = "
                       f"{src.pa_deg:g} deg East of North (PA_EoN = 90 - PA_published mod 180).")
        out.append(write_source(src, Path(out_dir) / f"{src.name}.toml", header=header))
    return out


if __name__ == "__main__":  # pragma: no cover - maintenance entry point
    for p in write_profiled_targets(sys.argv[1] if len(sys.argv) > 1 else BUILTIN_SOURCES):
        print(p)
