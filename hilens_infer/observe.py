"""Observing time for a frequency-integrated HI detection with MeerKAT (METHOD.md "Observing time (MeerKAT)").

The formula (METHOD.md)::

    tau = (R * SEFD / S_HI * w_nat / w_robust)^2 * dnu / (2 N_a (N_a - 1)) * (1 + A_gal / A_beam)

with tau in s, SEFD in Jy (per antenna, at nu_obs = 1420.405751768 MHz / (1 + z)), S_HI in Jy Hz,
dnu (the line width) in Hz, N_a antennas, w_robust / w_nat = 0.8 (Briggs robust = 0.5),
A_gal the lensed image area above 1 % of its peak and A_beam the synthesized-beam area.

Dimensional check (done; the METHOD.md form is consistent, no correction needed)
-------------------------------------------------------------------------------
Derivation: sigma_S = SEFD / (w sqrt(2 N(N-1) dnu tau)) [Jy, Stokes I, 2 polarisations, N(N-1)/2 baselines, one channel of width dnu] -> integrated-flux noise sigma_int = sigma_S dnu [Jy Hz] -> R = S_HI / sigma_int -> tau = (R SEFD / (w S_HI))^2 dnu / (2 N(N-1)) : [Jy^2 / (Jy Hz)^2] [Hz] = 1/Hz = s.

(w = w_robust / w_nat <= 1 is the factor by which robust weighting lowers the point-source sensitivity
relative to natural weighting.) The per-channel radiometer equation above is the one the SARAO
spectral-line calculator uses, rms = 2 k_B (T_sys/eta) / (A sqrt(N(N-1) dnu tau)) / sqrt(N_pol) with
N_pol = 2 and SEFD = 2 k_B (T_sys/eta) / A (ska-sa/MeerKAT-Cookbook, commit 0ca792f,
``utility/MeerKAT_Mosaic_Calculator_base.py``, ``getrms``). The factor (1 + A_gal/A_beam) is METHOD.md's
resolved-source penalty: the noise of a flux summed over an aperture of A_gal/A_beam independent beams
grows as sqrt(A_gal/A_beam), so tau grows linearly with it; the "1 +" joins the unresolved limit.

Presets and where their numbers come from: see :data:`MEERKAT_L` and :data:`MEERKAT_UHF`.
SKA-Mid presets are deliberately **absent**: no published per-dish SEFD table for SKA1-Mid Band 1/2
could be found with the search tools available (Braun et al. 2019, arXiv:1912.12699, gives the design
inputs but its tables were not retrievable); pass ``sefd_jy`` explicitly for SKA-Mid.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .constants import C_KMS, C_MS, NU_HI_MHZ
from .errors import InputError
from .validate import finite, finite_array, in_range

#: Boltzmann constant, J/K (exact, SI 2019)
K_BOLTZMANN = 1.380649e-23
#: 1 Jy in W m^-2 Hz^-1
JY = 1.0e-26
#: Gaussian beam area / (FWHM_maj * FWHM_min) = pi / (4 ln 2)
GAUSS_AREA_FACTOR = math.pi / (4.0 * math.log(2.0))
#: METHOD.md default: w_robust / w_nat for Briggs robust = 0.5
DEFAULT_WEIGHT_RATIO = 0.8
#: METHOD.md default number of MeerKAT antennas taking part (of 64). SARAO guarantees >= 58 and
#: reports 60-62 typically available (SARAO "MeerKAT specifications" page, Table 1 notes).
DEFAULT_ANTENNAS = 60

# ---- MeerKAT L band: measured T_sys/eta (SARAO) ------------------------------------------------------
#: MeerKAT L-band T_sys/eta [K] against frequency [MHz], "Measured MeerKAT Specs" / "Fitted values from
#: recent work" in SARAO's own calculators: ska-sa/MeerKAT-Cookbook (commit 0ca792f, 2021-01-28),
#: utility/MeerKAT_Mosaic_Calculator_base.py (getrms) and utility/MeerKAT_Spectral_line_sensitivity_
#: Calculator.ipynb. Array-average measurement; the calculators pair it with a 13.5 m geometric dish.
#: Certainty: measured, band-average over antennas; at the ~5 % level (elevation, RFI and sky
#: temperature towards the target are not included). Band edges (1670 MHz) rise steeply.
MEERKAT_L_TSYS_ETA_K = (
    (881.0, 24.87730995), (913.875, 24.49771763), (946.75, 24.16024859), (979.625, 23.64646727),
    (1012.5, 24.07896985), (1045.375, 23.79283849), (1078.25, 22.70843003), (1111.125, 22.93770384),
    (1144.0, 22.84885476), (1176.875, 22.12287765), (1209.75, 21.49206455), (1242.625, 21.16654511),
    (1275.5, 20.96656328), (1308.375, 20.6466135), (1341.25, 20.46467585), (1374.125, 20.35819618),
    (1407.0, 20.33486544), (1439.875, 20.45917325), (1472.75, 20.46422681), (1505.625, 20.53214192),
    (1538.5, 21.29373981), (1571.375, 20.78716734), (1604.25, 20.91109069), (1637.125, 21.14846713),
    (1670.0, 24.40091906),
)
#: geometric dish diameter the SARAO T_sys/eta table refers to, m (same source)
MEERKAT_DISH_DIAMETER_M = 13.5


def sefd_from_tsys_eta_jy(tsys_over_eta_k, dish_diameter_m=MEERKAT_DISH_DIAMETER_M):
    """SEFD [Jy] = 2 k_B (T_sys/eta) / (pi D^2 / 4) for T_sys/eta in K and a dish diameter D in m.

    Standard definition (e.g. Thompson, Moran & Swenson, "Interferometry and Synthesis in Radio
    Astronomy", 3rd ed., Sect. 1.3); 2 k_B / A = 19.29 Jy/K for D = 13.5 m.
    """
    area_m2 = math.pi * (float(dish_diameter_m) / 2.0) ** 2
    return 2.0 * K_BOLTZMANN * np.asarray(tsys_over_eta_k, dtype=float) / area_m2 / JY


# ---- MeerKAT UHF: model of the SKAO sensitivity calculator --------------------------------------------
def meerkat_sefd_model_jy(nu_mhz, t_atm_k: float = 2.0):
    """Model SEFD [Jy] of one MeerKAT dish below 1.02 GHz (UHF receiver), at frequency ``nu_mhz`` [MHz].

    No measured UHF T_sys/eta table could be found (SARAO's public calculators tabulate L band only), so
    the UHF preset uses the MeerKAT-dish model of the SKAO sensitivity calculator (Python package
    ``skasz.senscalc``: ``TelParams.calculate_Trcv``, ``calculate_Tspl``, ``calculate_dish_efficiency``,
    ``Celestial``; it implements the inputs of Braun et al. 2019, arXiv:1912.12699):

    * T_rcv = 11 - 4.5 (nu_GHz - 0.58) K (MeerKAT, nu < 1.02 GHz); spill-over T_spl = 4 K;
    * T_sky = T_CMB (2.73 K) + T_gal, T_gal = 17.1 K (0.408/nu_GHz)^2.75 (the calculator's
      50th-percentile Galactic value; the target direction is not used here);
    * T_atm = ``t_atm_k`` (2 K default). This number is **not** from the source (the calculator
      interpolates a lookup table that was not retrievable); dry-air zenith emission below 1 GHz is
      ~1.5-2.5 K, so +-0.5 K, i.e. +-2.5 % in SEFD;
    * aperture efficiency eta = eta_f eta_ph eta_d, eta_f = 0.8 - 0.04 |log10 nu_GHz|,
      eta_ph = exp(-(2 pi delta / lambda)^2) with delta = 2 sqrt(0.89 (480 um)^2 + 0.98 (265 um)^2),
      eta_d = 1 - 20 (lambda/D)^1.5, D = 13.97 m (the calculator's MeerKAT dish size);
    * SEFD = 2 k_B T_sys / (eta pi D^2/4).

    Certainty: a design model, not a measurement. Against SARAO's measured L-band T_sys/eta
    (:data:`MEERKAT_L_TSYS_ETA_K`) the same model (with its L-band T_rcv) lies between -4 % and +11 %
    over 881-1640 MHz (checked in tests/test_observe.py), i.e. it is slightly conservative; take
    +-15 % for the UHF values (e.g. 520 Jy at 823 MHz). Elevation and the high-frequency (Planck)
    correction of the calculator are ignored (< 0.1 K below 1 GHz).
    """
    nu_ghz = np.asarray(nu_mhz, dtype=float) / 1e3
    if np.any(nu_ghz <= 0) or not np.all(np.isfinite(nu_ghz)):
        raise InputError(f"nu_mhz must be finite and > 0, got {nu_mhz!r}")
    t_rcv = np.where(nu_ghz < 1.02, 11.0 - 4.5 * (nu_ghz - 0.58), 7.5 + 6.8 * np.abs(nu_ghz - 1.65) ** 1.5)
    t_sys = t_rcv + 4.0 + 2.73 + 17.1 * (0.408 / nu_ghz) ** 2.75 + float(t_atm_k)
    lam_m = C_MS / (nu_ghz * 1e9)
    d_m = 13.97
    eta_f = 0.8 - np.abs(0.04 * np.log10(nu_ghz))
    delta_m = 2.0 * math.sqrt(0.89 * 480e-6**2 + 0.98 * 265e-6**2)
    eta_ph = np.exp(-((2.0 * math.pi * delta_m / lam_m) ** 2))
    eta_d = 1.0 - 20.0 * (lam_m / d_m) ** 1.5
    eta = eta_f * eta_ph * eta_d
    return 2.0 * K_BOLTZMANN * t_sys / (eta * math.pi * (d_m / 2.0) ** 2) / JY


# ---- synthesized beam ------------------------------------------------------------------------------
#: MeerKAT synthesized-beam FWHM (minor axis) at Briggs robust = 0.5, arcsec, full L band (taken as
#: its centre, 1284 MHz), declination -19 deg, 60 antennas: SARAO "MeerKAT continuum sensitivity
#: calculator" v1.1 (ska-sa/MeerKAT-Cookbook commit 0ca792f, utility/continuum_sensitivity_calculator.html,
#: array ``synth_beam`` against ``briggs``: robust -0.5 -> 7.65", 0 -> 10.9", 0.5 -> 17.5").
#: Certainty: low (+-30 %): it depends on imager, gridding, declination and taper; the page notes beams
#: are elliptical and quotes the minor axis. Using the minor axis for both axes makes A_beam small and
#: tau conservative for resolved sources. Pass ``beam_area_arcsec2`` for the real beam of your cube.
MEERKAT_ROBUST05_FWHM_ARCSEC = 17.4973
#: frequency the beam above refers to, MHz (centre of the 856-1712 MHz L band)
MEERKAT_BEAM_REF_MHZ = 1284.0


@dataclass(frozen=True)
class TelescopeBand:
    """A receiver band: frequency range, per-antenna SEFD table and default synthesized beam.

    ``sefd_mhz``/``sefd_jy`` are tabulated SEFD (Jy per antenna) against frequency (MHz), interpolated
    linearly; outside the table but inside [``nu_min_mhz``, ``nu_max_mhz``] the edge value is held
    (and a note is returned). The beam FWHM scales as ``beam_fwhm_ref_arcsec * beam_ref_mhz / nu``
    (same array, same weighting: the uv coverage in wavelengths scales with 1/lambda).
    """

    name: str
    label: str
    nu_min_mhz: float
    nu_max_mhz: float
    sefd_mhz: tuple
    sefd_jy: tuple
    sefd_source: str
    n_antennas_total: int
    default_antennas: int
    beam_fwhm_ref_arcsec: float
    beam_ref_mhz: float
    beam_source: str
    #: range where the operator guarantees sensitivity (notes are returned outside it), MHz
    spec_min_mhz: float = field(default=None)
    spec_max_mhz: float = field(default=None)

    def contains(self, nu_mhz: float) -> bool:
        """True if ``nu_mhz`` [MHz] lies inside the band."""
        return self.nu_min_mhz <= nu_mhz <= self.nu_max_mhz

    def check(self, nu_mhz: float, z=None) -> None:
        """Raise :class:`InputError` naming the band, its range and nu_obs if ``nu_mhz`` is outside the band."""
        if not self.contains(nu_mhz):
            zs = f" (HI at z = {z:g})" if z is not None else ""
            raise InputError(
                f"band {self.name!r} ({self.label}, {self.nu_min_mhz:g}-{self.nu_max_mhz:g} MHz) does not cover "
                f"nu_obs = {nu_mhz:.3f} MHz{zs}"
            )

    def sefd_at(self, nu_mhz: float) -> float:
        """SEFD per antenna [Jy] at ``nu_mhz`` [MHz] (linear interpolation of the table)."""
        self.check(nu_mhz)
        return float(np.interp(nu_mhz, np.asarray(self.sefd_mhz), np.asarray(self.sefd_jy)))

    def beam_fwhm_arcsec(self, nu_mhz: float) -> float:
        """Default synthesized-beam FWHM [arcsec] at ``nu_mhz`` [MHz] (scales as 1/nu)."""
        return self.beam_fwhm_ref_arcsec * self.beam_ref_mhz / float(nu_mhz)

    def beam_area_arcsec2(self, nu_mhz: float) -> float:
        """Default synthesized-beam area [arcsec^2] = pi FWHM^2 / (4 ln 2) at ``nu_mhz`` [MHz] (circular)."""
        return GAUSS_AREA_FACTOR * self.beam_fwhm_arcsec(nu_mhz) ** 2

    def notes_at(self, nu_mhz: float) -> list:
        """Caveats for ``nu_mhz`` [MHz]: outside the SEFD table or outside the guaranteed range."""
        notes = []
        if nu_mhz < self.sefd_mhz[0] or nu_mhz > self.sefd_mhz[-1]:
            notes.append(f"nu_obs = {nu_mhz:.3f} MHz is outside the {self.name!r} SEFD table "
                         f"({self.sefd_mhz[0]:g}-{self.sefd_mhz[-1]:g} MHz): edge value held")
        if self.spec_min_mhz is not None and not (self.spec_min_mhz <= nu_mhz <= self.spec_max_mhz):
            notes.append(f"nu_obs = {nu_mhz:.3f} MHz is outside the range where SARAO guarantees sensitivity "
                         f"({self.spec_min_mhz:g}-{self.spec_max_mhz:g} MHz)")
        return notes


_L_MHZ = tuple(f for f, _ in MEERKAT_L_TSYS_ETA_K)
_L_JY = tuple(float(s) for s in sefd_from_tsys_eta_jy([t for _, t in MEERKAT_L_TSYS_ETA_K]))
_UHF_MHZ = tuple(float(f) for f in np.linspace(580.0, 1015.0, 88))  # 5 MHz grid
_UHF_JY = tuple(float(s) for s in meerkat_sefd_model_jy(np.asarray(_UHF_MHZ)))

#: MeerKAT L band. Range 856-1712 MHz (digitised band; SARAO guarantees 900-1670 MHz, "MeerKAT
#: specifications" page, Table 1). SEFD from SARAO's measured T_sys/eta (:data:`MEERKAT_L_TSYS_ETA_K`),
#: 392-480 Jy (392 Jy at 1407 MHz); SARAO's continuum calculator uses an average 420 Jy. 64 antennas.
MEERKAT_L = TelescopeBand(
    name="l", label="MeerKAT L band", nu_min_mhz=856.0, nu_max_mhz=1712.0,
    sefd_mhz=_L_MHZ, sefd_jy=_L_JY,
    sefd_source="SARAO measured Tsys/eta (ska-sa/MeerKAT-Cookbook 0ca792f utility/MeerKAT_Mosaic_Calculator_base.py), "
                "SEFD = 2 k_B (Tsys/eta) / (pi (13.5 m)^2 / 4)",
    n_antennas_total=64, default_antennas=DEFAULT_ANTENNAS,
    beam_fwhm_ref_arcsec=MEERKAT_ROBUST05_FWHM_ARCSEC, beam_ref_mhz=MEERKAT_BEAM_REF_MHZ,
    beam_source="SARAO continuum sensitivity calculator v1.1, robust 0.5 minor axis 17.5\" at L band, scaled as 1/nu",
    spec_min_mhz=900.0, spec_max_mhz=1670.0,
)

#: MeerKAT UHF band. Range 580-1015 MHz (SARAO "MeerKAT specifications" page, Table 1; 544-1088 MHz is
#: digitised but not guaranteed). SEFD from the SKAO-calculator MeerKAT model
#: (:func:`meerkat_sefd_model_jy`): 697 Jy at 580 MHz, 521 Jy at 823 MHz, 460 Jy at 1015 MHz (+-15 %).
MEERKAT_UHF = TelescopeBand(
    name="uhf", label="MeerKAT UHF band", nu_min_mhz=580.0, nu_max_mhz=1015.0,
    sefd_mhz=_UHF_MHZ, sefd_jy=_UHF_JY,
    sefd_source="model: SKAO sensitivity calculator (skasz.senscalc) MeerKAT Trcv/Tspl/Tsky/efficiency, "
                "Braun et al. 2019 arXiv:1912.12699; T_atm = 2 K assumed; +-15 %",
    n_antennas_total=64, default_antennas=DEFAULT_ANTENNAS,
    beam_fwhm_ref_arcsec=MEERKAT_ROBUST05_FWHM_ARCSEC, beam_ref_mhz=MEERKAT_BEAM_REF_MHZ,
    beam_source="SARAO continuum sensitivity calculator v1.1, robust 0.5 minor axis 17.5\" at 1284 MHz, scaled as 1/nu",
    spec_min_mhz=580.0, spec_max_mhz=1015.0,
)

#: presets by name (lower case)
BANDS = {"uhf": MEERKAT_UHF, "l": MEERKAT_L}
_ALIASES = {"u": "uhf", "meerkat-uhf": "uhf", "meerkat_uhf": "uhf", "l-band": "l", "lband": "l",
            "meerkat-l": "l", "meerkat_l": "l"}


def get_band(band) -> TelescopeBand:
    """The :class:`TelescopeBand` for a preset name ('uhf', 'l', case-insensitive) or the band itself."""
    if isinstance(band, TelescopeBand):
        return band
    key = str(band).strip().lower()
    key = _ALIASES.get(key, key)
    if key not in BANDS:
        raise InputError(f"band must be one of {sorted(BANDS)} (or a TelescopeBand), got {band!r}")
    return BANDS[key]


# ---- lensed image area -------------------------------------------------------------------------------
def galaxy_area_arcsec2(image, pixel_area_arcsec2: float, threshold: float = 0.01) -> float:
    """Area [arcsec^2] of the pixels of ``image`` brighter than ``threshold`` times its peak (METHOD.md A_gal).

    ``image`` is any 2-D (or n-D) array of surface brightness (NumPy or JAX; any unit, only ratios to
    the peak matter); ``pixel_area_arcsec2`` the solid angle of one pixel in arcsec^2; ``threshold``
    the fraction of the peak (METHOD.md: 1 %). All lensed images together count (multiple images add).
    Not jit-able (counts pixels on the host).
    """
    img = finite_array("image", np.asarray(image))
    if img.size == 0:
        raise InputError("image must not be empty")
    pix = in_range("pixel_area_arcsec2", pixel_area_arcsec2, 0, None, lo_open=True, unit="arcsec^2")
    thr = in_range("threshold", threshold, 0, 1, lo_open=True, hi_open=True)
    peak = float(img.max())
    if not peak > 0:
        raise InputError(f"image must have a positive peak to define an area above {thr:g} of it, got peak {peak!r}")
    return float(np.count_nonzero(img > thr * peak)) * pix


# ---- observing time ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ObservingTime:
    """Result of :func:`observing_time_hours`: the time and every input used (units in the names)."""

    hours: float
    seconds: float
    point_source_hours: float          # the same without the resolution factor
    resolution_factor: float           # 1 + A_gal / A_beam
    flux_jyhz: float
    z: float
    nu_obs_mhz: float
    dnu_hz: float
    width_kms: float
    snr: float
    sefd_jy: float
    sefd_source: str
    band: str | None
    antennas: int
    weight_ratio: float                # w_robust / w_nat
    beam_area_arcsec2: float | None
    beam_source: str | None
    galaxy_area_arcsec2: float
    notes: tuple = ()

    def to_dict(self) -> dict:
        """Plain JSON-serialisable dict of all fields."""
        d = asdict(self)
        d["notes"] = list(self.notes)
        return d


def _positive(name, value, unit=""):
    return in_range(name, value, 0, None, lo_open=True, unit=unit)


def _antennas(value) -> int:
    if isinstance(value, bool):
        raise InputError(f"antennas must be an integer >= 2, got {value!r}")
    v = finite("antennas", value)
    if v != int(v) or v < 2:
        raise InputError(f"antennas must be an integer >= 2, got {value!r}")
    return int(v)


def observing_time_hours(flux_jyhz, z, sefd_jy=None, band=None, beam_area_arcsec2=None, galaxy_area_arcsec2=0.0,
                         snr=5.0, width_kms=200.0, antennas=DEFAULT_ANTENNAS,
                         weight_ratio=DEFAULT_WEIGHT_RATIO) -> ObservingTime:
    """On-source time for a frequency-integrated HI detection at signal-to-noise ``snr`` (METHOD.md).

    tau [s] = (snr * SEFD / (weight_ratio * S_HI))^2 * dnu / (2 N (N-1)) * (1 + A_gal / A_beam)

    Derivation: sigma_S = SEFD / (w sqrt(2 N(N-1) dnu tau)) per channel of width dnu [Jy], sigma_int = sigma_S dnu [Jy Hz], snr = S_HI / sigma_int, so tau = (snr SEFD / (w S_HI))^2 dnu / (2 N(N-1)) in (Jy / Jy Hz)^2 Hz = s.

    Parameters
    ----------
    flux_jyhz : lensed integrated HI flux S_HI, Jy Hz (> 0).
    z : HI redshift (>= 0); nu_obs = 1420.405751768 MHz / (1 + z).
    sefd_jy : SEFD per antenna, Jy (> 0). Overrides the band's table when given.
    band : preset name ('uhf', 'l') or :class:`TelescopeBand`; supplies the SEFD at nu_obs and the
        default beam, and nu_obs must lie inside it. One of ``sefd_jy`` / ``band`` is required.
    beam_area_arcsec2 : synthesized-beam area A_beam, arcsec^2 (> 0); default the band's robust-0.5
        beam at nu_obs. Needed only when ``galaxy_area_arcsec2`` > 0.
    galaxy_area_arcsec2 : lensed image area above 1 % of its peak, arcsec^2 (>= 0; 0 = unresolved);
        see :func:`galaxy_area_arcsec2`.
    snr : required signal-to-noise R of the integrated flux (> 0).
    width_kms : rest-frame line width W, km/s (> 0); dnu = nu_obs W / c is the observed width in Hz.
    antennas : number of antennas N (integer >= 2; METHOD.md default 60 of MeerKAT's 64).
    weight_ratio : w_robust / w_nat in (0, 1] (METHOD.md: 0.8 for Briggs robust = 0.5).

    Returns an :class:`ObservingTime` with ``hours``, ``seconds`` and every input used.
    """
    s = _positive("flux_jyhz", flux_jyhz, "Jy Hz")
    z = in_range("z", z, 0, None)
    r = _positive("snr", snr)
    w_kms = _positive("width_kms", width_kms, "km/s")
    n = _antennas(antennas)
    wr = in_range("weight_ratio", weight_ratio, 0, 1, lo_open=True)
    a_gal = in_range("galaxy_area_arcsec2", galaxy_area_arcsec2, 0, None, unit="arcsec^2")

    nu_mhz = NU_HI_MHZ / (1.0 + z)
    dnu_hz = nu_mhz * 1e6 * w_kms / C_KMS

    tb = get_band(band) if band is not None else None
    notes = []
    if tb is not None:
        tb.check(nu_mhz, z)
        if n > tb.n_antennas_total:
            raise InputError(f"antennas must be <= {tb.n_antennas_total} for band {tb.name!r}, got {n}")
        notes += tb.notes_at(nu_mhz)
    if sefd_jy is not None:
        sefd = _positive("sefd_jy", sefd_jy, "Jy")
        sefd_src = "user"
    elif tb is not None:
        sefd = tb.sefd_at(nu_mhz)
        sefd_src = tb.sefd_source
    else:
        raise InputError("give sefd_jy (Jy per antenna) or band (one of %s)" % sorted(BANDS))

    if beam_area_arcsec2 is not None:
        a_beam = _positive("beam_area_arcsec2", beam_area_arcsec2, "arcsec^2")
        beam_src = "user"
    elif tb is not None:
        a_beam = tb.beam_area_arcsec2(nu_mhz)
        beam_src = tb.beam_source
    else:
        a_beam, beam_src = None, None
    if a_gal > 0 and a_beam is None:
        raise InputError("beam_area_arcsec2 (arcsec^2) is needed when galaxy_area_arcsec2 > 0 and no band is given")

    res = 1.0 + (a_gal / a_beam if a_gal > 0 else 0.0)
    tau_pt = (r * sefd / (wr * s)) ** 2 * dnu_hz / (2.0 * n * (n - 1))
    tau = tau_pt * res
    if not math.isfinite(tau):
        raise InputError(f"observing time overflows (tau = {tau!r} s); check flux_jyhz = {s!r}")
    return ObservingTime(
        hours=tau / 3600.0, seconds=tau, point_source_hours=tau_pt / 3600.0, resolution_factor=res,
        flux_jyhz=s, z=z, nu_obs_mhz=nu_mhz, dnu_hz=dnu_hz, width_kms=w_kms, snr=r,
        sefd_jy=sefd, sefd_source=sefd_src, band=tb.name if tb is not None else None,
        antennas=n, weight_ratio=wr, beam_area_arcsec2=a_beam, beam_source=beam_src,
        galaxy_area_arcsec2=a_gal, notes=tuple(notes),
    )


__all__ = [
    "TelescopeBand", "MEERKAT_L", "MEERKAT_UHF", "BANDS", "get_band", "ObservingTime",
    "observing_time_hours", "galaxy_area_arcsec2", "meerkat_sefd_model_jy", "sefd_from_tsys_eta_jy",
    "MEERKAT_L_TSYS_ETA_K", "DEFAULT_WEIGHT_RATIO", "DEFAULT_ANTENNAS",
]
