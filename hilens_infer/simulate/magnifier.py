"""The fast path for users: :class:`Magnifier`, mu_HI of HI disks behind one lens model for one source, from
the user's own parameter values (scalars or arrays), fast from the second call on.

It owns what repeated calls need: the lens model (loaded once), the source's position in the lens frame,
one ray-traced grid per pixel level (:func:`~hilens_infer.simulate.magnify_draws`) sized from a declared mass
range (default 8-11, the prior range of the simulations) and R_c range (default the prior's +-6 sigma; or one
R_c exactly), so the grids never depend on the values asked for; a level's grid is built the first time a disk
needs it and kept in the object. The compiled kernels are shared by every grid and draw count (and stored in
the persistent compilation cache, :mod:`hilens_infer.jaxcache`). Numbers are those of ``magnify_draws``
(the simulations' method: each disk on the coarsest pixel level that resolves it, its rays within the tail
radius, float32 rays with float64 block sums, |d mu| / mu ~ 1e-8).
"""
from __future__ import annotations

import math

import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import InputError
from ..jaxcache import enable as enable_jax_cache
from ..lens.base import check_source_behind
from ..lens.registry import load_lens
from ..sources import load_source
from ..raytrace import GridSettings
from ..validate import LOG_MHI_RANGE, in_range, source_redshift
from .grids import compile_ahead, magnify_draws, prepare_level_grids, source_q_min
from .priors import LN_RC_MEAN, NuisancePriors


class Magnifier:
    """mu_HI (and lensed flux) of Obreschkow HI disks at one source position behind one lens model.

    Parameters
    ----------
    lens:
        A LensModel, or a lens spec for :func:`~hilens_infer.lens.registry.load_lens` (analytic spec, ``.par``,
        ``X.fits,Y.fits``, a catalogue name) with ``z_lens`` where it needs one.
    source:
        A :class:`~hilens_infer.sources.Source` or a source name/TOML path (its redshift, position from its
        images or RA/Dec, and fixed orientation if it has one); or None and ``z`` with ``ra_deg``/``dec_deg`` or
        ``centre_arcsec`` (source-plane x East, y North in the lens frame, arcsec).
    log_mhi_range:
        (lo, hi) log10 M_HI/Msun the grids are sized for (default (8, 11)). Masses outside it are still traced
        correctly, on an extra grid made for them each call (slow): declare the range you will use.
    r_c:
        None (default): grids sized for ln R_c within +-6 sigma of the prior (-0.1 +- 0.3), and calls without
        ``r_c`` use the prior median exp(-0.1). A value: R_c fixed exactly (grids sized for it; the default of
        every call).
    q_min:
        Smallest axis ratio cos i the grids resolve (default: from the source's fixed orientation, else
        hi.disk.Q_MIN, any inclination).
    settings, cosmology, position:
        Ray-tracer accuracy (default ``GridSettings()``), cosmology (default Planck15), how a Source is placed
        (``Source.source_offsets`` mode).

    Examples
    --------
    >>> m = Magnifier("sis:theta_e=20,ra=39.97134,dec=-1.58226", z_lens=0.375, z=1.0, centre_arcsec=(0.0, 30.0))
    >>> m.mu(9.5, inc_deg=60.0, pa_deg=30.0)             # one disk (the first call builds its level's grid)
    >>> m.prepare()                                      # or build every level's grid now
    >>> m.mu(np.linspace(8, 11, 1000), inc_deg=60.0, pa_deg=np.linspace(0, 180, 1000))  # arrays broadcast
    """

    def __init__(self, lens, source=None, *, z_lens: float | None = None, z: float | None = None,
                 ra_deg: float | None = None, dec_deg: float | None = None, centre_arcsec=None,
                 log_mhi_range=(8.0, 11.0), r_c: float | None = None, q_min: float | None = None,
                 settings: GridSettings | None = None, cosmology: Cosmology | None = None, position: str = "auto"):
        enable_jax_cache()  # the persistent compilation cache, once per process
        if isinstance(lens, str):
            lens = load_lens(lens, z_lens)
        self.lens = lens
        self.cosmology = cosmology or default_cosmology()
        self.settings = settings or GridSettings()
        self.source = None
        if source is not None:
            if z is not None or ra_deg is not None or dec_deg is not None or centre_arcsec is not None:
                raise InputError("give either source or z with ra_deg/dec_deg or centre_arcsec, not both")
            self.source = load_source(source)
            self.z = float(self.source.z)
            self.centre_arcsec = tuple(float(v) for v in self.source.source_offsets(lens, self.cosmology, position))
        else:
            if z is None:
                raise InputError("Magnifier needs a source, or z (source redshift) and its position")
            self.z = source_redshift("z", z)
            check_source_behind(float(lens.z_lens), self.z)
            if centre_arcsec is not None:
                if ra_deg is not None or dec_deg is not None:
                    raise InputError("give ra_deg/dec_deg or centre_arcsec, not both")
                self.centre_arcsec = tuple(float(v) for v in centre_arcsec)
            elif ra_deg is not None and dec_deg is not None:
                ra = in_range("ra_deg", ra_deg, -360.0, 360.0, unit="deg")
                dec = in_range("dec_deg", dec_deg, -90.0, 90.0, unit="deg")
                self.centre_arcsec = tuple(float(v) for v in lens.frame.to_offsets(ra, dec))
                if not all(math.isfinite(v) for v in self.centre_arcsec):
                    raise InputError(f"ra_deg, dec_deg = {ra!r}, {dec!r}: not on the lens's tangent plane "
                                     f"(more than 90 deg from its reference)")
            elif ra_deg is not None or dec_deg is not None:
                raise InputError(f"give both ra_deg and dec_deg (got ra_deg={ra_deg!r}, dec_deg={dec_deg!r}), "
                                 f"or centre_arcsec")
            else:
                raise InputError("Magnifier needs the source position: ra_deg and dec_deg, or centre_arcsec")
            if len(self.centre_arcsec) != 2 or not all(math.isfinite(v) for v in self.centre_arcsec):
                raise InputError(f"centre_arcsec must be two finite numbers (x East, y North), got {centre_arcsec!r}")
        lo, hi = (float(v) for v in log_mhi_range)
        if not (LOG_MHI_RANGE[0] <= lo < hi <= LOG_MHI_RANGE[1]):
            raise InputError(f"log_mhi_range must be (lo, hi) with {LOG_MHI_RANGE[0]:g} <= lo < hi <= "
                             f"{LOG_MHI_RANGE[1]:g} (log10 Msun), got {log_mhi_range!r}")
        self.log_mhi_range = (lo, hi)
        if r_c is not None and not (math.isfinite(float(r_c)) and float(r_c) > 0):
            raise InputError(f"r_c must be a finite number > 0, got {r_c!r}")
        self.r_c = None if r_c is None else float(r_c)
        self.q_min = float(q_min) if q_min is not None else source_q_min(self.source)
        self._grids: dict = {}  # the level grids (summary, RayTable) of this lens and source, built on demand

    @property
    def n_grids(self) -> int:
        """Number of level grids built so far."""
        return len(self._grids)

    def prepare(self) -> "Magnifier":
        """Build now every level grid the declared ranges can need (else each is built by the first disk that
        needs it); returns self. After it, every call within the ranges is evaluation only."""
        compile_ahead(self.lens, self.z, self.cosmology)
        prepare_level_grids(self.lens, self.z, self.centre_arcsec, self.settings, self.cosmology, NuisancePriors(),
                            cache_key="magnifier", log_mhi_range=self.log_mhi_range, q_min=self.q_min,
                            rc_range=self._rc_range(), grid_cache=self._grids)
        return self

    def _rc_range(self):
        return None if self.r_c is None else (self.r_c, self.r_c)

    def _defaults(self, r_c, inc_deg, pa_deg):
        src = self.source
        if r_c is None:
            r_c = self.r_c if self.r_c is not None else math.exp(LN_RC_MEAN)
        if inc_deg is None:
            if src is None or src.inc_deg is None:
                raise InputError("inc_deg is required (the source has no fixed orientation)")
            inc_deg = src.inc_deg
        if pa_deg is None:
            if src is None or src.pa_deg is None:
                raise InputError("pa_deg is required (the source has no fixed orientation)")
            pa_deg = src.pa_deg
        return r_c, inc_deg, pa_deg

    def magnify(self, log_mhi, r_c=None, inc_deg=None, pa_deg=None) -> dict:
        """``{"mu", "r_d_kpc", "flux_jyhz", "grids"}`` of disks (arguments broadcast; arrays of their shape):
        log10 M_HI/Msun, R_c, inclination (deg, 0 = face on), PA of the major axis (deg East of North)."""
        r_c, inc_deg, pa_deg = self._defaults(r_c, inc_deg, pa_deg)
        arrs = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (log_mhi, r_c, inc_deg, pa_deg)))
        shape = arrs[0].shape
        lm, rc, inc, pa = (a.ravel() for a in arrs)
        lo, hi = LOG_MHI_RANGE   # as the CLI's --log-mhi and HIDisk: a log M_HI of 2 would allocate ~84 GiB
        for name, v, ok in (("log_mhi", lm, (lm >= lo) & (lm <= hi)), ("r_c", rc, np.isfinite(rc) & (rc > 0)),
                            ("inc_deg", inc, (inc >= 0) & (inc <= 90)), ("pa_deg", pa, np.isfinite(pa))):
            if not np.all(ok):
                bad = int(np.argmax(~ok))
                where = f"{name}[{bad}]" if lm.size > 1 else name
                raise InputError(f"{where} = {float(v[bad]):g} is out of range (log_mhi in [{lo:g}, {hi:g}] "
                                 f"log10 Msun, r_c > 0, inc_deg in [0, 90], pa_deg finite)")
        nz = NuisancePriors()
        rc_range = self._rc_range()
        res = magnify_draws(self.lens, self.z, self.centre_arcsec,
                            {"log_mhi": lm, "r_c": rc, "inc_deg": inc, "pa_deg": pa}, self.settings, self.cosmology,
                            nz, cache_key="magnifier", log_mhi_range=self.log_mhi_range, q_min=self.q_min,
                            rc_range=rc_range, grid_cache=self._grids)
        flux = np.asarray(self.cosmology.hi_flux_jyhz(lm, res["mu"], self.z), float)
        return {"mu": res["mu"].reshape(shape), "r_d_kpc": res["r_d_kpc"].reshape(shape),
                "flux_jyhz": flux.reshape(shape), "grids": res["grids"]}

    def mu(self, log_mhi, r_c=None, inc_deg=None, pa_deg=None):
        """mu_HI of disks: a float for scalar arguments, else an array of their broadcast shape (see
        :meth:`magnify`; ``r_c`` default: the fixed R_c, else exp(-0.1); ``inc_deg``/``pa_deg`` default: the
        source's fixed orientation)."""
        mu = self.magnify(log_mhi, r_c, inc_deg, pa_deg)["mu"]
        return float(mu) if mu.ndim == 0 else mu

    def flux_jyhz(self, log_mhi, r_c=None, inc_deg=None, pa_deg=None):
        """Lensed HI flux S_HI [Jy Hz] = mu M_HI / (49.7 D_L^2) (METHOD.md) of disks, as :meth:`mu`."""
        f = self.magnify(log_mhi, r_c, inc_deg, pa_deg)["flux_jyhz"]
        return float(f) if f.ndim == 0 else f

    def __repr__(self) -> str:
        name = getattr(self.lens, "name", type(self.lens).__name__)
        return (f"Magnifier(lens={name!r}, z={self.z}, centre_arcsec=({self.centre_arcsec[0]:.3f}, "
                f"{self.centre_arcsec[1]:.3f}), log_mhi_range={self.log_mhi_range}, r_c={self.r_c}, "
                f"grids built: {self.n_grids})")
