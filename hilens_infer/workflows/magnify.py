"""``hilens magnify`` as one call: :func:`magnify_at` ray traces one HI disk at a sky position behind a lens model."""
from __future__ import annotations

from ..cosmology import default_cosmology
from ..lens.registry import load_lens
from ..raytrace import GridSettings, magnify_hi_disk

__all__ = ["magnify_at"]


def magnify_at(lens_spec: str, source_ra: float, source_dec: float, z: float, log_mhi: float, inc_deg: float,
               pa_deg: float, r_c: float, *, z_lens: float | None = None, settings: GridSettings | None = None,
               image=None) -> dict:
    """mu_HI and S_HI of an HI disk of log10 M_HI = ``log_mhi`` [log10 Msun] at (``source_ra``, ``source_dec``)
    [deg] and redshift ``z`` behind ``lens_spec`` (``z_lens`` for analytic specs and maps), inclination
    ``inc_deg`` and position angle ``pa_deg`` East of North [deg], concentration ``r_c``, traced with ``settings``
    in the default cosmology; ``image``: a FITS path for the lensed image. Returns the result's record
    (:meth:`~hilens_infer.raytrace.MagnifyResult.to_dict`) with the inputs, ``z_lens`` and ``image``."""
    lens = load_lens(lens_spec, z_lens)
    x, y = lens.frame.to_offsets(source_ra, source_dec)
    res = magnify_hi_disk(lens, float(x), float(y), z, log_mhi, inc_deg, pa_deg, r_c,
                          settings=settings or GridSettings(), cosmology=default_cosmology())
    if image:
        res.write_image(image)
    out = res.to_dict()
    out.update({"inc_deg": inc_deg, "pa_deg": pa_deg, "r_c": r_c, "source_ra": source_ra, "source_dec": source_dec,
                "z_lens": lens.z_lens, "image": image})
    return out
