"""The 21-cm line of one HI disk from the same rays as mu_HI: intrinsic and lensed line profiles, mu(v), statistics.

Method (docs/velocity.md):

* every ray (image-plane sub-ray of :class:`~hilens_infer.raytrace.grid.SourcePlaneGrid`, weight w_i arcsec^2, at
  source-plane position beta_i) carries the flux w_i Sigma(beta_i) (Sigma the projected Obreschkow disk of
  :mod:`hilens_infer.hi.disk`) and the line-of-sight velocity of the disk at beta_i: with u_i along the projected
  major axis and v_i the de-projected minor-axis offset (the same de-projection as the surface density),
  R_i = sqrt(u_i^2 + v_i^2), cos(phi_i) = u_i / R_i and v_los,i = V(R_i) sin(i) cos(phi_i) (thin disk in circular
  rotation; V from :class:`~hilens_infer.hi.kinematics.DiskKinematics`). The half of the major axis at PA (East
  of North) recedes;
* the ray's flux is spread over the channels by the disk's Gaussian dispersion sigma, integrated exactly over each
  channel: the fraction in [u_lo, u_hi) is Phi((u_hi - v)/sigma) - Phi((u_lo - v)/sigma) (Phi the normal
  distribution function, written with erf), so the fractions of adjacent channels telescope and the channel sum is
  the ray's flux to rounding, whatever the channel width. Only the 2K + 1 channels about a ray's own channel are
  evaluated (K from 8 sigma plus one channel: the omitted tails are < 1e-15 of a ray's flux);
* channels are uniform in observed frequency (as a correlator's), centred on the systemic frequency
  nu_HI / (1 + z); their edges in the source-frame velocity u follow from the relativistic Doppler factor composed
  with (1 + z) (:func:`~hilens_infer.hi.kinematics.source_velocity_kms`);
* the intrinsic (unlensed) profile is the same sum over a source-plane quadrature of the disk: Gauss-Legendre in
  the disk-plane radius and a uniform grid in azimuth, mapped onto the sky (weights q R dR dphi arcsec^2).

mu(v) per channel is lensed / intrinsic flux. The lensed profile's channel sum times the flux per mass is exactly
what :func:`~hilens_infer.raytrace.magnify.magnify_hi_disk` reports as ``flux_jyhz`` (the same rays and weights).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..constants import C_KMS, NU_HI_MHZ
from ..errors import InputError
from ..hi.disk import disk_constants, surface_density_from_constants
from ..hi.kinematics import (DiskKinematics, observed_frequency_mhz, optical_velocity_kms, radio_velocity_kms,
                             source_velocity_kms)
from ..validate import in_range

#: rays per compiled chunk of the binning kernel (fixed shape: one compile per window size and channel count)
CHUNK_RAYS = 1 << 15
#: half-width of a ray's channel window in dispersions (the normal tail beyond 8 sigma is 6e-16)
WINDOW_SIGMAS = 8.0
_CURVE_CODE = {"arctan": 0, "polyex": 1}


# ---- channels --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ChannelGrid:
    """Spectral channels uniform in observed frequency, ordered by increasing source-frame velocity (decreasing
    frequency).

    ``z``: source redshift (the systemic velocity, u = 0, is at nu_HI / (1 + z)); ``nu_edges_mhz`` (n + 1,) the
    channel edges in MHz, decreasing.
    """

    z: float
    nu_edges_mhz: np.ndarray

    @property
    def n(self) -> int:
        """Number of channels."""
        return int(self.nu_edges_mhz.size - 1)

    @property
    def width_hz(self) -> np.ndarray:
        """Channel widths in Hz (positive; all equal up to rounding)."""
        return -np.diff(self.nu_edges_mhz) * 1e6

    @property
    def freq_mhz(self) -> np.ndarray:
        """Channel centre frequencies, MHz."""
        return 0.5 * (self.nu_edges_mhz[1:] + self.nu_edges_mhz[:-1])

    @property
    def u_edges_kms(self) -> np.ndarray:
        """Channel edges in source-frame line-of-sight velocity (km/s, increasing; 0 = systemic)."""
        return source_velocity_kms(self.nu_edges_mhz, self.z)

    @property
    def u_kms(self) -> np.ndarray:
        """Channel centres in source-frame velocity (km/s): the velocity of each centre frequency."""
        return source_velocity_kms(self.freq_mhz, self.z)

    @property
    def radio_velocity_kms(self) -> np.ndarray:
        """Channel centres in the observer's radio convention, c (1 - nu/nu_HI) (km/s)."""
        return radio_velocity_kms(self.freq_mhz)

    @property
    def optical_velocity_kms(self) -> np.ndarray:
        """Channel centres in the observer's optical convention, c (nu_HI/nu - 1) (km/s)."""
        return optical_velocity_kms(self.freq_mhz)


def channels_from_velocity_edges(z: float, u_edges_kms) -> ChannelGrid:
    """Channels whose edges are the given source-frame velocities (km/s, increasing): frequencies
    :func:`~hilens_infer.hi.kinematics.observed_frequency_mhz` of them (uniform in u, not in frequency; for
    comparisons with codes that grid in velocity)."""
    u = np.asarray(u_edges_kms, dtype=np.float64)
    if u.ndim != 1 or u.size < 2 or not np.all(np.diff(u) > 0):
        raise InputError("u_edges_kms must be an increasing 1-d array of at least two edges")
    return ChannelGrid(z=float(in_range("z", z, 0.0, None)), nu_edges_mhz=np.asarray(observed_frequency_mhz(u, z)))


def channel_grid(z: float, channel_kms: float, half_width_kms: float) -> ChannelGrid:
    """Channels of width ``channel_kms`` (km/s at the systemic frequency: d nu = nu_sys channel_kms / c) covering
    source-frame velocities |u| <= ``half_width_kms`` at least, centred on nu_sys = nu_HI / (1 + z), an odd number
    of channels (one centred on the systemic velocity). nu_HI = :data:`~hilens_infer.constants.NU_HI_MHZ`."""
    z = in_range("z", z, 0.0, None)
    dv = in_range("channel_kms", channel_kms, 0.0, None, lo_open=True, unit="km/s")
    hw = in_range("half_width_kms", half_width_kms, 0.0, 0.1 * C_KMS, lo_open=True, unit="km/s")
    nu_sys = NU_HI_MHZ / (1.0 + z)
    dnu = nu_sys * dv / C_KMS
    # |u| <= hw spans nu_sys / D(+hw) .. nu_sys / D(-hw) (D the Doppler factor): the high-frequency side is wider
    b = hw / C_KMS
    span = nu_sys * (math.sqrt((1.0 + b) / (1.0 - b)) - 1.0)
    m = max(0, int(math.ceil(span / dnu - 0.5)))
    edges = nu_sys - (np.arange(-m, m + 2) - 0.5) * dnu
    return ChannelGrid(z=float(z), nu_edges_mhz=edges)


def channels_for(kinematics: DiskKinematics, inc_deg: float, z: float, channel_kms: float = 10.0) -> ChannelGrid:
    """The :func:`channel_grid` that holds a disk's whole line: |u| <= V_max sin(i) + 8 sigma + 2 channels, with
    V_max the largest speed of the rotation curve out to 100 turnover radii (the curves are monotonic for
    alpha >= 0)."""
    r = np.linspace(0.0, 100.0 * kinematics.r_turn_kpc, 2001)
    vmax = float(np.max(np.asarray(kinematics.rotation_speed(r))))
    hw = vmax * math.sin(math.radians(inc_deg)) + WINDOW_SIGMAS * kinematics.sigma_kms + 2.0 * channel_kms
    return channel_grid(z, channel_kms, hw)


# ---- per-ray velocities and the binning kernel -----------------------------------------------------------
def _kin_array(kin: DiskKinematics, inc_rad: float, kpc_per_arcsec: float) -> jnp.ndarray:
    return jnp.asarray([kin.v_flat_kms, kin.r_turn_kpc, kin.polyex_alpha, math.sin(inc_rad), kpc_per_arcsec,
                        kin.sigma_kms], dtype=float)


def _vlos(bx, by, c, k, curve: int):
    """v_los (km/s) at source-plane points from DiskConstants ``c`` and the kinematic array ``k``."""
    dx = bx - c.x0
    dy = by - c.y0
    u = dx * c.sin_pa + dy * c.cos_pa
    v = (dx * c.cos_pa - dy * c.sin_pa) * c.inv_q
    r_arc = jnp.sqrt(u * u + v * v)
    r = r_arc * k[4]
    x = r / k[1]
    if curve == 0:
        vr = (2.0 / jnp.pi) * k[0] * jnp.arctan(x)
    else:
        vr = k[0] * (-jnp.expm1(-x)) * (1.0 + k[2] * x)
    cos_phi = jnp.where(r_arc > 0.0, u / jnp.where(r_arc > 0.0, r_arc, 1.0), 0.0)
    return vr * k[3] * cos_phi


def _cdf(t, sigma):
    """Phi(t / sigma) (normal distribution function, via erf); the Heaviside step (1/2 at 0) when sigma = 0."""
    safe = jnp.where(sigma > 0.0, sigma, 1.0)
    return jnp.where(sigma > 0.0, 0.5 * (1.0 + jax.scipy.special.erf(t / (math.sqrt(2.0) * safe))),
                     0.5 * (1.0 + jnp.sign(t)))


def _bin_core(v, f, sigma, u_edges, k_window: int):
    """Per-channel sum of f spread by Normal(v, sigma) over the channels [u_edges[j], u_edges[j+1])."""
    n = u_edges.shape[0] - 1
    idx = jnp.searchsorted(u_edges, v, side="right") - 1
    j = idx[:, None] + jnp.arange(-k_window, k_window + 1)[None, :]
    valid = (j >= 0) & (j < n)
    jc = jnp.clip(j, 0, n - 1)
    frac = _cdf(u_edges[jc + 1] - v[:, None], sigma) - _cdf(u_edges[jc] - v[:, None], sigma)
    contrib = jnp.where(valid, frac * f[:, None], 0.0)
    return jnp.zeros(n).at[jc.ravel()].add(contrib.ravel())


@partial(jax.jit, static_argnames=("curve", "k_window"))
def _rays_chunk(bx, by, w, c, k, u_edges, curve: int, k_window: int):
    f = w * surface_density_from_constants(bx, by, c)
    return _bin_core(_vlos(bx, by, c, k, curve), f, k[5], u_edges, k_window)


def _window(sigma_kms: float, u_edges: np.ndarray) -> int:
    dmin = float(np.min(np.diff(u_edges)))
    return int(math.ceil(WINDOW_SIGMAS * sigma_kms / dmin)) + 1


def bin_line(v_kms, flux, sigma_kms: float, u_edges_kms) -> np.ndarray:
    """Channel sums (units of ``flux``) of point fluxes ``flux`` at line-of-sight velocities ``v_kms`` (km/s), each
    broadened by a Gaussian of dispersion ``sigma_kms`` (>= 0) integrated exactly over the channels
    [u_edges[j], u_edges[j+1]) (increasing edges, km/s): Phi differences via erf (a Gaussian's distribution
    function), so the channel sum of a point inside the band is its flux to rounding."""
    u_edges = jnp.asarray(u_edges_kms, dtype=float)
    sigma = in_range("sigma_kms", sigma_kms, 0.0, None, unit="km/s")
    return np.asarray(_bin_core(jnp.asarray(v_kms, dtype=float), jnp.asarray(flux, dtype=float), sigma, u_edges,
                                _window(sigma, np.asarray(u_edges))))


def ray_velocities(bx, by, params: dict, kinematics: DiskKinematics, kpc_per_arcsec: float):
    """Line-of-sight velocity (km/s, source frame, positive receding) of the disk at source-plane points (bx, by)
    (arcsec, lens frame): v_los = V(R) sin(i) cos(phi), R and phi the de-projected disk-plane radius and azimuth
    from the receding half of the major axis (at PA). ``params``: :data:`~hilens_infer.raytrace.profiles.HI_DISK`
    parameters (scalars); ``kpc_per_arcsec`` the source's scale. jnp."""
    c = _constants(params)
    k = _kin_array(kinematics, float(params["inc_rad"]), kpc_per_arcsec)
    return _vlos(jnp.asarray(bx, dtype=float), jnp.asarray(by, dtype=float), c, k, _CURVE_CODE[kinematics.curve])


def _constants(params: dict):
    p = {key: float(np.asarray(params[key])) for key in ("x0", "y0", "r_d_arcsec", "r_c", "mass", "inc_rad",
                                                          "pa_rad")}
    return disk_constants(p["x0"], p["y0"], p["r_d_arcsec"], p["r_c"], p["mass"], p["inc_rad"], p["pa_rad"])


def rays_line_flux(x, y, w, params: dict, kinematics: DiskKinematics, kpc_per_arcsec: float,
                   channels: ChannelGrid) -> np.ndarray:
    """sum_i w_i Sigma(beta_i) f_ij per channel j (units of ``params["mass"]``: Msun for :func:`hi_disk_params`) for
    rays at source-plane positions (x, y) (arcsec) with weights w (arcsec^2), f_ij the exact channel fraction of ray
    i's Gaussian line (:func:`bin_line`). Fixed-size jitted chunks of :data:`CHUNK_RAYS` rays (padded with
    zero-weight rays)."""
    x, y, w = (np.asarray(a, dtype=np.float64).ravel() for a in (x, y, w))
    c = _constants(params)
    k = _kin_array(kinematics, float(np.asarray(params["inc_rad"])), kpc_per_arcsec)
    u_edges = channels.u_edges_kms
    kw = _window(kinematics.sigma_kms, u_edges)
    ue = jnp.asarray(u_edges)
    code = _CURVE_CODE[kinematics.curve]
    out = np.zeros(channels.n)
    for s in range(0, x.size, CHUNK_RAYS):
        e = min(s + CHUNK_RAYS, x.size)
        pad = CHUNK_RAYS - (e - s)
        bx = np.concatenate([x[s:e], np.full(pad, c.x0)])
        by = np.concatenate([y[s:e], np.full(pad, c.y0)])
        bw = np.concatenate([w[s:e], np.zeros(pad)])
        out += np.asarray(_rays_chunk(bx, by, bw, c, k, ue, code, kw))
    return out


def source_plane_quadrature(params: dict, n_radius: int = 256, n_phi: int = 2048, x_max: float = 60.0):
    """Quadrature nodes (x, y, w) of the unlensed disk on the sky (arcsec, arcsec, arcsec^2): Gauss-Legendre in the
    disk-plane radius R / r_d on [0, ``x_max``] (``n_radius`` nodes; the exponential disk's mass beyond 60 r_d is
    (1 + 60) e^-60 < 1e-24 of it, Freeman 1970, ApJ 160, 811) times a uniform midpoint grid of ``n_phi`` azimuths,
    mapped onto the sky by the thin-disk projection of :func:`~hilens_infer.hi.disk.projected_surface_density`
    (weights q R dR dphi, q the projected axis ratio with its floor). sum w Sigma equals ``params["mass"]`` to
    ~1e-12."""
    c = _constants(params)
    xg, wg = np.polynomial.legendre.leggauss(int(n_radius))
    rd = 1.0 / float(c.inv_rd)
    r = 0.5 * x_max * (xg + 1.0) * rd
    wr = 0.5 * x_max * wg * rd
    phi = (np.arange(int(n_phi)) + 0.5) * (2.0 * np.pi / n_phi)
    q = 1.0 / float(c.inv_q)
    R, P = np.meshgrid(r, phi, indexing="ij")
    u = R * np.cos(P)
    v = R * np.sin(P) * q
    sp, cp = float(c.sin_pa), float(c.cos_pa)
    x = float(c.x0) + u * sp + v * cp
    y = float(c.y0) + u * cp - v * sp
    w = np.broadcast_to((q * wr * r * (2.0 * np.pi / n_phi))[:, None], R.shape)
    return x.ravel(), y.ravel(), w.ravel()


# ---- profiles and their statistics ------------------------------------------------------------------------
@dataclass(frozen=True)
class ProfileStatistics:
    """Statistics of a line profile (velocities in the source frame, km/s; 0 = systemic).

    ``w50_kms``, ``w20_kms``: widths between the outermost points where the flux density reaches 50 % / 20 % of the
    profile's peak, searched from each edge inwards and linearly interpolated between channel centres (the HIPASS
    convention of Koribalski et al. 2004, AJ 128, 16); ``v50_kms`` their midpoint; ``centroid_kms`` the
    flux-weighted mean velocity; ``peak_asymmetry``: peak flux density on the receding side of v50 over that on the
    approaching side; ``flux_asymmetry``: integrated flux receding / approaching about v50 (the channel that holds v50
    split in proportion; the flux ratio of
    Espada et al. 2011, A&A 532, A117, written receding over approaching); ``peak_jy`` the peak flux density.
    Multiply source-frame widths by (1 + z) for observed optical-convention widths.
    """

    w50_kms: float
    w20_kms: float
    v50_kms: float
    centroid_kms: float
    peak_jy: float
    peak_asymmetry: float
    flux_asymmetry: float

    def to_dict(self) -> dict:
        """The statistics as a plain dict."""
        return dict(self.__dict__)


def _edge_crossing(u, s, level, from_low: bool) -> float:
    idx = np.nonzero(s >= level)[0]
    if idx.size == 0:
        return float("nan")
    j = int(idx[0]) if from_low else int(idx[-1])
    k = j - 1 if from_low else j + 1
    if k < 0 or k >= s.size:
        return float(u[j])
    # linear interpolation between the outer channel k (below the level) and j (at or above it)
    t = (level - s[k]) / (s[j] - s[k])
    return float(u[k] + t * (u[j] - u[k]))


def profile_statistics(u_kms, flux_density_jy, width_hz=None) -> ProfileStatistics:
    """:class:`ProfileStatistics` of a profile sampled at channel centres ``u_kms`` (increasing, km/s) with flux
    densities ``flux_density_jy`` (Jy); ``width_hz`` the channel widths (for the integrated fluxes; default equal)."""
    u = np.asarray(u_kms, dtype=float)
    s = np.asarray(flux_density_jy, dtype=float)
    dw = np.ones_like(s) if width_hz is None else np.asarray(width_hz, dtype=float)
    if u.shape != s.shape or u.size < 3:
        raise InputError(f"a profile needs >= 3 channels and as many velocities, got {u.size} and {s.size}")
    peak = float(s.max())
    if not peak > 0:
        raise InputError("the profile has no positive flux density")
    lo50, hi50 = _edge_crossing(u, s, 0.5 * peak, True), _edge_crossing(u, s, 0.5 * peak, False)
    lo20, hi20 = _edge_crossing(u, s, 0.2 * peak, True), _edge_crossing(u, s, 0.2 * peak, False)
    v50 = 0.5 * (lo50 + hi50)
    rec, app = u > v50, u < v50
    f = s * dw
    # channel extents from the centres (midpoints; the end channels mirrored): the channel holding v50 is split
    mid = 0.5 * (u[1:] + u[:-1])
    lo_e = np.concatenate([[2 * u[0] - mid[0]], mid])
    hi_e = np.concatenate([mid, [2 * u[-1] - mid[-1]]])
    f_rec = np.clip((hi_e - v50) / (hi_e - lo_e), 0.0, 1.0) * f
    return ProfileStatistics(
        w50_kms=hi50 - lo50, w20_kms=hi20 - lo20, v50_kms=v50, centroid_kms=float(np.sum(f * u) / np.sum(f)),
        peak_jy=peak,
        peak_asymmetry=float(s[rec].max() / s[app].max()) if rec.any() and app.any() else float("nan"),
        flux_asymmetry=float(f_rec.sum() / (f - f_rec).sum()) if rec.any() and app.any() else float("nan"))


@dataclass(frozen=True)
class LineProfile:
    """One line profile on a :class:`ChannelGrid`: ``flux_jyhz`` the flux per channel (Jy Hz)."""

    channels: ChannelGrid
    flux_jyhz: np.ndarray

    @property
    def flux_density_jy(self) -> np.ndarray:
        """Flux density per channel, Jy (channel flux over channel width in Hz)."""
        return self.flux_jyhz / self.channels.width_hz

    @property
    def total_jyhz(self) -> float:
        """Integrated flux, Jy Hz: sum of flux density x channel width."""
        return float(np.sum(self.flux_jyhz))

    def statistics(self) -> ProfileStatistics:
        """:func:`profile_statistics` of this profile (source-frame velocities)."""
        return profile_statistics(self.channels.u_kms, self.flux_density_jy, self.channels.width_hz)


@dataclass(frozen=True)
class LensedSpectrum:
    """Intrinsic and lensed line profiles of one disk on the same channels, and mu(v)."""

    intrinsic: LineProfile
    lensed: LineProfile
    kinematics: DiskKinematics

    @property
    def channels(self) -> ChannelGrid:
        """The common channels."""
        return self.lensed.channels

    @property
    def mu_channel(self) -> np.ndarray:
        """mu per channel: lensed / intrinsic flux (NaN where the intrinsic flux is below 1e-12 of its peak)."""
        i = self.intrinsic.flux_jyhz
        ok = i > 1e-12 * i.max()
        return np.where(ok, self.lensed.flux_jyhz / np.where(ok, i, 1.0), np.nan)

    @property
    def mu(self) -> float:
        """Total magnification of the line, lensed / intrinsic integrated flux."""
        return self.lensed.total_jyhz / self.intrinsic.total_jyhz

    def to_columns(self) -> dict:
        """One row per channel: ``freq_mhz``, ``velocity_kms`` (source frame), ``radio_velocity_kms``,
        ``optical_velocity_kms``, ``flux_intrinsic_jy``, ``flux_lensed_jy``, ``mu``, ``channel_width_hz``."""
        ch = self.channels
        return {"freq_mhz": ch.freq_mhz, "velocity_kms": ch.u_kms, "radio_velocity_kms": ch.radio_velocity_kms,
                "optical_velocity_kms": ch.optical_velocity_kms, "flux_intrinsic_jy": self.intrinsic.flux_density_jy,
                "flux_lensed_jy": self.lensed.flux_density_jy, "mu": self.mu_channel, "channel_width_hz": ch.width_hz}


def intrinsic_profile(params: dict, kinematics: DiskKinematics, kpc_per_arcsec: float, channels: ChannelGrid,
                      flux_per_mass: float, n_radius: int = 256, n_phi: int = 2048) -> LineProfile:
    """The unlensed line profile (Jy Hz per channel) of the disk ``params`` (:data:`HI_DISK` parameters, mass in
    Msun) with ``kinematics``: :func:`rays_line_flux` over :func:`source_plane_quadrature`, times ``flux_per_mass``
    (Jy Hz per Msun, 1 / (49.7 D_L^2), Meyer et al. 2017 Eq. 50)."""
    x, y, w = source_plane_quadrature(params, n_radius, n_phi)
    return LineProfile(channels, flux_per_mass * rays_line_flux(x, y, w, params, kinematics, kpc_per_arcsec,
                                                                channels))


def lensed_profile(grid, params: dict, kinematics: DiskKinematics, kpc_per_arcsec: float, channels: ChannelGrid,
                   flux_per_mass: float) -> LineProfile:
    """The lensed line profile (Jy Hz per channel) from every ray of a
    :class:`~hilens_infer.raytrace.grid.SourcePlaneGrid` (``grid.ray_arrays()``: the rays and weights of its mu),
    times ``flux_per_mass`` (Jy Hz per Msun)."""
    x, y, w = grid.ray_arrays()
    return LineProfile(channels, flux_per_mass * rays_line_flux(x, y, w, params, kinematics, kpc_per_arcsec,
                                                                channels))


def hi_disk_spectrum(result, kinematics: DiskKinematics, channel_kms: float = 10.0,
                     channels: ChannelGrid | None = None) -> LensedSpectrum:
    """Intrinsic and lensed 21-cm line of the disk of a :class:`~hilens_infer.raytrace.magnify.MagnifyResult` with
    the given ``kinematics``, on ``channels`` (default :func:`channels_for` the disk at ``channel_kms``). The
    lensed profile's integral equals ``result.flux_jyhz`` (same rays), the intrinsic one mu-free S_HI."""
    p = result.params
    kpa = result.r_d_kpc / float(np.asarray(p["r_d_arcsec"]))
    inc_deg = math.degrees(float(np.asarray(p["inc_rad"])))
    ch = channels or channels_for(kinematics, inc_deg, result.z, channel_kms)
    intr = intrinsic_profile(p, kinematics, kpa, ch, result.flux_per_mass)
    lens = lensed_profile(result.grid, p, kinematics, kpa, ch, result.flux_per_mass)
    return LensedSpectrum(intrinsic=intr, lensed=lens, kinematics=kinematics)


# ---- lensed cube -------------------------------------------------------------------------------------------
@partial(jax.jit, static_argnames=("curve", "k_window"))
def _window_chunk(bx, by, w, c, k, u_edges, curve: int, k_window: int):
    """(channel index (n, 2K+1), flux fraction x ray flux (n, 2K+1)) of each ray: :func:`_bin_core` unsummed."""
    f = w * surface_density_from_constants(bx, by, c)
    v = _vlos(bx, by, c, k, curve)
    n = u_edges.shape[0] - 1
    j = (jnp.searchsorted(u_edges, v, side="right") - 1)[:, None] + jnp.arange(-k_window, k_window + 1)[None, :]
    valid = (j >= 0) & (j < n)
    jc = jnp.clip(j, 0, n - 1)
    frac = _cdf(u_edges[jc + 1] - v[:, None], k[5]) - _cdf(u_edges[jc] - v[:, None], k[5])
    return jc, jnp.where(valid, frac * f[:, None], 0.0)


def lensed_cube(result, kinematics: DiskKinematics, channels: ChannelGrid, pad: int = 2):
    """The lensed cube of a :class:`~hilens_infer.raytrace.magnify.MagnifyResult`'s disk: (cube[n_chan, ny, nx] in
    Jy/pixel per channel, 2-D celestial WCS of the image plane, North up, East left). Pixel (i, j) holds the flux of
    its own rays (plain or refined sub-rays, as in mu) in each channel (:func:`rays_line_flux`), over the channel
    width; the cube's sum times the channel width is ``result.flux_jyhz``."""
    g = result.grid
    p = result.params
    kpa = result.r_d_kpc / float(np.asarray(p["r_d_arcsec"]))
    c = _constants(p)
    k = _kin_array(kinematics, float(np.asarray(p["inc_rad"])), kpa)
    ue = jnp.asarray(channels.u_edges_kms)
    kw = _window(kinematics.sigma_kms, channels.u_edges_kms)
    code = _CURVE_CODE[kinematics.curve]
    plain = np.ones(g.n_pixels, bool)
    plain[g.ref_rows] = False
    rows = [np.nonzero(plain)[0], np.asarray(g.ref_rows)]
    sets = [(np.asarray(g.bx)[rows[0]], np.asarray(g.by)[rows[0]], rows[0]),
            (np.asarray(g.rbx), np.asarray(g.rby), rows[1])]
    flux = np.zeros((g.n_pixels, channels.n))
    for bx, by, pix in sets:
        if bx.size == 0:
            continue
        w = g.pixel_arcsec**2 / bx.shape[1]
        pix_r = np.repeat(pix, bx.shape[1])
        x, y = bx.ravel(), by.ravel()
        for s in range(0, x.size, CHUNK_RAYS):
            e = min(s + CHUNK_RAYS, x.size)
            pad_n = CHUNK_RAYS - (e - s)
            jc, contrib = _window_chunk(np.concatenate([x[s:e], np.full(pad_n, c.x0)]),
                                        np.concatenate([y[s:e], np.full(pad_n, c.y0)]),
                                        np.concatenate([np.full(e - s, w), np.zeros(pad_n)]), c, k, ue, code, kw)
            jc, contrib = np.asarray(jc)[: e - s], np.asarray(contrib)[: e - s]
            np.add.at(flux, (np.broadcast_to(pix_r[s:e, None], jc.shape), jc), contrib)
    i0, i1, j0, j1 = g.lattice_bounds()
    i0, j0, i1, j1 = i0 - pad, j0 - pad, i1 + pad, j1 + pad
    cube = np.zeros((channels.n, j1 - j0 + 1, i1 - i0 + 1))
    cube[:, g.ij[:, 1] - j0, g.ij[:, 0] - i0] = (flux * result.flux_per_mass / channels.width_hz).T
    cx, cy = -0.5 * (i0 + i1) * g.pixel_arcsec, 0.5 * (j0 + j1) * g.pixel_arcsec
    wcs = g.frame.grid_wcs(cube.shape[2], cube.shape[1], g.pixel_arcsec, cx, cy)
    return cube, wcs


def write_lensed_cube(path, result, kinematics: DiskKinematics, channels: ChannelGrid,
                      beam_arcsec: tuple | None = None) -> None:
    """Write the lensed cube (:func:`lensed_cube`) as FITS: axes RA---TAN, DEC--TAN, FREQ (Hz, channel 1 at the
    lowest velocity, RESTFRQ = nu_HI, SPECSYS = SOURCE: frequencies in the source's frame shifted by 1 + z), in
    Jy/pixel, or with ``beam_arcsec`` = (BMAJ, BMIN, BPA) (FWHM arcsec, arcsec, deg East of North) convolved with
    that elliptical Gaussian (the map padded by 4 BMAJ so the wings stay in it) and in Jy/beam (x the beam area pi BMAJ BMIN / (4 ln 2) in pixels; the Gaussian FWHM
    = 2 sqrt(2 ln 2) sigma), with BMAJ/BMIN/BPA in the header (degrees)."""
    from astropy.convolution import Gaussian2DKernel, convolve_fft
    from astropy.io import fits

    pad = 2
    if beam_arcsec is not None:   # room for the beam's wings: 4 FWHM beyond the outermost ray's pixel
        pad += int(math.ceil(4.0 * float(beam_arcsec[0]) / result.grid.pixel_arcsec))
    cube, wcs = lensed_cube(result, kinematics, channels, pad=pad)
    hdr = wcs.to_header()
    bunit = "Jy/pixel"
    if beam_arcsec is not None:
        bmaj, bmin, bpa = (float(v) for v in beam_arcsec)
        in_range("BMAJ", bmaj, 0.0, None, lo_open=True, unit="arcsec")
        in_range("BMIN", bmin, 0.0, bmaj, lo_open=True, unit="arcsec")
        pix = result.grid.pixel_arcsec
        f2s = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
        # Gaussian2DKernel's theta is counter-clockwise from +x (pixel axis 1 = West); PA is from North to East
        ker = Gaussian2DKernel(x_stddev=bmaj * f2s / pix, y_stddev=bmin * f2s / pix,
                               theta=math.radians(bpa) + math.pi / 2.0)
        ker.normalize("integral")
        beam_pix = math.pi * bmaj * bmin / (4.0 * math.log(2.0)) / pix**2
        cube = np.stack([convolve_fft(ch, ker.array, normalize_kernel=False, boundary="fill") for ch in cube])
        cube *= beam_pix
        hdr["BMAJ"], hdr["BMIN"], hdr["BPA"] = bmaj / 3600.0, bmin / 3600.0, bpa
        bunit = "Jy/beam"
    hdr["WCSAXES"] = 3
    hdr["CTYPE3"], hdr["CUNIT3"] = "FREQ", "Hz"
    hdr["CRPIX3"], hdr["CRVAL3"] = 1.0, float(channels.freq_mhz[0] * 1e6)
    hdr["CDELT3"] = float((channels.freq_mhz[1] - channels.freq_mhz[0]) * 1e6)
    hdr["RESTFRQ"] = NU_HI_MHZ * 1e6
    hdr["SPECSYS"] = "SOURCE"
    hdr["BUNIT"] = bunit
    hdr["ZSOURCE"] = (result.z, "source redshift")
    hdr["MU_HI"] = (result.mu, "total HI magnification")
    fits.PrimaryHDU(data=cube.astype(np.float64), header=hdr).writeto(path, overwrite=True)
