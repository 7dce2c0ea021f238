"""``hilens magnify`` as one call: :func:`magnify_at` ray traces one HI disk at a sky position behind a lens model,
optionally with its 21-cm line (intrinsic and lensed spectrum, lensed cube) from the same rays."""
from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from ..cosmology import default_cosmology
from ..hi.disk import DEFAULT_R_C
from ..errors import InputError
from ..hi.kinematics import SIGMA_HI_KMS, X_TURN_DEFAULT, DiskKinematics, disk_kinematics
from ..lens.registry import expand_lens_specs, load_lens
from ..outputs import write_text_atomic
from ..validate import in_range
from ..raytrace import GridSettings, hi_disk_spectrum, magnify_hi_disk
from ..raytrace.spectrum import channels_for, write_lensed_cube
from ..sources import load_source

__all__ = ["LineSettings", "magnify_at", "line_profiles_for_source", "SPECTRUM_COLUMNS"]

#: the columns of ``--spectrum``, in order (:meth:`~hilens_infer.raytrace.LensedSpectrum.to_columns`)
SPECTRUM_COLUMNS = ("freq_mhz", "velocity_kms", "radio_velocity_kms", "optical_velocity_kms", "flux_intrinsic_jy",
                    "flux_lensed_jy", "mu", "channel_width_hz")


@dataclass(frozen=True)
class LineSettings:
    """The disk's kinematics for the line (docs/velocity.md): ``v_flat_kms`` [km/s] given, or from the Lelli et al.
    2019 baryonic Tully-Fisher relation with ``log_mstar`` [log10 Msun] (M_b = M* + 1.33 M_HI); turnover radius
    ``x_turn`` r_d; dispersion ``sigma_kms`` [km/s]; rotation ``curve``; ``channel_kms`` [km/s, source frame]."""

    log_mstar: float | None = None
    v_flat_kms: float | None = None
    x_turn: float = X_TURN_DEFAULT
    sigma_kms: float = SIGMA_HI_KMS
    curve: str = "arctan"
    channel_kms: float = 10.0

    def __post_init__(self):
        # checked here, before any ray is traced (the kinematics themselves need the disk's r_d)
        if (self.v_flat_kms is None) == (self.log_mstar is None):
            raise InputError("the line needs exactly one of log_mstar (the flat speed from the baryonic Tully-Fisher "
                             "relation) or v_flat_kms")
        if self.log_mstar is not None:
            in_range("log_mstar", self.log_mstar, 4.0, 13.0, unit="(log10 Msun)")
        if self.v_flat_kms is not None:
            in_range("v_flat_kms", self.v_flat_kms, 0.0, 1000.0, lo_open=True, unit="km/s")
        in_range("sigma_kms", self.sigma_kms, 0.0, 200.0, unit="km/s")
        in_range("x_turn", self.x_turn, 0.0, None, lo_open=True)
        in_range("channel_kms", self.channel_kms, 0.0, 500.0, lo_open=True, unit="km/s")

    def kinematics(self, log_mhi: float, r_d_kpc: float) -> DiskKinematics:
        """The :class:`~hilens_infer.hi.DiskKinematics` of a disk of ``log_mhi`` [log10 Msun] and scale length
        ``r_d_kpc`` [kpc]."""
        if self.v_flat_kms is not None:
            return DiskKinematics(v_flat_kms=self.v_flat_kms, r_turn_kpc=self.x_turn * r_d_kpc,
                                  sigma_kms=self.sigma_kms, curve=self.curve)
        return disk_kinematics(log_mhi, self.log_mstar, r_d_kpc, x_turn=self.x_turn, sigma_kms=self.sigma_kms,
                               curve=self.curve)


def magnify_at(lens_spec: str, source_ra: float, source_dec: float, z: float, log_mhi: float, inc_deg: float,
               pa_deg: float, r_c: float, *, z_lens: float | None = None, settings: GridSettings | None = None,
               image=None, spectrum=None, cube=None, line: LineSettings | None = None,
               beam_arcsec: tuple | None = None) -> dict:
    """mu_HI and S_HI of an HI disk of log10 M_HI = ``log_mhi`` [log10 Msun] at (``source_ra``, ``source_dec``)
    [deg] and redshift ``z`` behind ``lens_spec`` (``z_lens`` for analytic specs and maps), inclination
    ``inc_deg`` and position angle ``pa_deg`` East of North [deg], concentration ``r_c``, traced with ``settings``
    in the default cosmology; ``image``: a FITS path for the lensed image.

    With ``line`` (:class:`LineSettings`), the 21-cm line from the same rays (:func:`~hilens_infer.raytrace.
    hi_disk_spectrum`): ``spectrum`` a CSV path (:data:`SPECTRUM_COLUMNS`, one row per channel: flux densities in
    Jy, so that sum(flux_lensed_jy x channel_width_hz) is the returned ``flux_jyhz``), ``cube`` a FITS path for the
    lensed cube (Jy/pixel, or Jy/beam with ``beam_arcsec`` = (BMAJ, BMIN, BPA) [arcsec, arcsec, deg]).

    Returns the result's record (:meth:`~hilens_infer.raytrace.MagnifyResult.to_dict`) with the inputs, ``z_lens``,
    ``image`` and, with a line, ``line``: kinematics, channels, the line's mu and both profiles' statistics (W50,
    W20, centroid, asymmetry; km/s in the source frame)."""
    if (spectrum or cube) and line is None:
        raise InputError("a spectrum or cube needs the disk's kinematics (line=LineSettings(...))")
    lens = load_lens(lens_spec, z_lens)
    x, y = lens.frame.to_offsets(source_ra, source_dec)
    res = magnify_hi_disk(lens, float(x), float(y), z, log_mhi, inc_deg, pa_deg, r_c,
                          settings=settings or GridSettings(), cosmology=default_cosmology())
    if image:
        res.write_image(image)
    out = res.to_dict()
    out.update({"inc_deg": inc_deg, "pa_deg": pa_deg, "r_c": r_c, "source_ra": source_ra, "source_dec": source_dec,
                "z_lens": lens.z_lens, "image": image})
    if line is not None:
        kin = line.kinematics(log_mhi, res.r_d_kpc)
        ch = channels_for(kin, inc_deg, z, line.channel_kms)
        sp = hi_disk_spectrum(res, kin, channels=ch)
        if spectrum:
            cols = sp.to_columns()
            buf = io.StringIO()
            np.savetxt(buf, np.column_stack([cols[k] for k in SPECTRUM_COLUMNS]), fmt="%.10g", delimiter=",",
                       header=",".join(SPECTRUM_COLUMNS), comments="")
            write_text_atomic(spectrum, buf.getvalue())
        if cube:
            write_lensed_cube(cube, res, kin, ch, beam_arcsec=beam_arcsec)
        out["line"] = {"kinematics": kin.describe(), "channel_kms": float(line.channel_kms), "n_channels": ch.n,
                       "mu_line": sp.mu, "flux_lensed_jyhz": sp.lensed.total_jyhz,
                       "flux_intrinsic_jyhz": sp.intrinsic.total_jyhz,
                       "intrinsic": sp.intrinsic.statistics().to_dict(), "lensed": sp.lensed.statistics().to_dict(),
                       "spectrum": str(spectrum) if spectrum else None, "cube": str(cube) if cube else None}
    return out


def line_profiles_for_source(source, lens_specs, log_mhi: float, line: LineSettings, *, inc_deg: float | None = None,
                             pa_deg: float | None = None, r_c: float = DEFAULT_R_C,
                             settings: GridSettings | None = None, progress=None) -> dict:
    """The 21-cm line of one disk of a catalogued ``source`` (name or TOML: redshift, images, orientation) behind
    each lens model of ``lens_specs`` (``@CLUSTER`` for every model of a cluster), on common channels: {model label:
    :class:`~hilens_infer.raytrace.LensedSpectrum`}, for :func:`~hilens_infer.plots.plot_line_profiles`.

    Each model places the source by its own images (:meth:`~hilens_infer.sources.Source.source_offsets`); the disk
    has log10 M_HI = ``log_mhi`` [log10 Msun], inclination and PA [deg, East of North] from the source record unless
    given (a record without them needs them), ``r_c``, and the kinematics of ``line``."""
    src = load_source(source)
    inc = src.inc_deg if inc_deg is None else float(inc_deg)
    pa = src.pa_deg if pa_deg is None else float(pa_deg)
    if inc is None or pa is None:
        raise InputError(f"source {src.name} records no orientation: give inc_deg and pa_deg")
    out = {}
    ch = None
    for spec in expand_lens_specs(lens_specs):
        lens = load_lens(spec)
        x, y = src.source_offsets(lens)
        res = magnify_hi_disk(lens, x, y, src.z, log_mhi, inc, pa, r_c, settings=settings or GridSettings(),
                              cosmology=default_cosmology())
        kin = line.kinematics(log_mhi, res.r_d_kpc)
        if ch is None:  # the same disk behind every model: one set of channels
            ch = channels_for(kin, inc, src.z, line.channel_kms)
        out[spec] = hi_disk_spectrum(res, kin, channels=ch)
        if progress:
            progress(f"{src.name} behind {spec}: mu_HI = {res.mu:.3f}, line mu = {out[spec].mu:.3f}")
    return out
