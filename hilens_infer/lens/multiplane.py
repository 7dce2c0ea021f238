"""The recursive multi-plane lens equation over any number of :class:`~hilens_infer.lens.base.LensModel` planes.

For lens planes at redshifts z_1 < z_2 < ... < z_N and a source at z_s, a ray that arrives at
the observer from angle theta crosses plane j at the angle

    theta_1 = theta,
    theta_j = theta_1 - sum_{i<j} (D_ij / D_j) alpha_hat_i(theta_i),        j = 2 .. N, s,

(Blandford & Narayan 1986, ApJ 310, 568, Eq. 11; Schneider, Ehlers & Falco 1992, "Gravitational
Lenses", Eq. 9.7a; McCully et al. 2014, MNRAS 443, 3631, Eq. 3), where D_ij is the
angular-diameter distance between planes i and j, D_j the one from the observer to plane j, and
alpha_hat_i the deflection of plane i *scaled to D_LS/D_S = 1* (exactly what every
``LensModel.deflection_arcsec`` returns, docs/architecture.md). The source position is
beta = theta_s. Planes at or behind the source (z_i >= z_s) do not act. With a single plane the
recursion reduces to beta = theta - (D_LS/D_S) alpha (METHOD.md).

:class:`MultiPlaneLens` itself satisfies ``LensModel``:

* ``source_positions`` does the recursion above;
* ``deflection_arcsec`` is defined only when there is one plane: with several planes the
  deflection field depends on the source redshift (the planes behind the first see rays already
  bent), so a single (x, y) -> alpha map would be ambiguous and silently wrong for some sources.
  It raises :class:`~hilens_infer.errors.InputError` naming the alternatives:
  :meth:`MultiPlaneLens.effective_deflection_arcsec` (theta - beta, rescaled to D_LS/D_S = 1 of
  the main plane, for one source redshift) or ``planes[i].deflection_arcsec`` (one plane alone).

The distance ratios are computed with ``cosmology`` (argument, else the object's own
``cosmology``, else the project's Planck 2015, METHOD.md).
"""
from __future__ import annotations

from typing import Callable, Sequence

import jax.numpy as jnp
import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import InputError
from .base import check_source_behind, cosmology_fingerprint, model_footprint, model_fingerprint

__all__ = ["MultiPlaneLens", "plane_distance_ratios", "trace_planes", "trace_with_ratios"]


def plane_distance_ratios(z_planes: Sequence[float], z_source: float, cosmology: Cosmology):
    """Distance ratios of the recursion for the planes in front of ``z_source``.

    Returns ``(active, ratios)``: ``active`` the indices (into ``z_planes``, which must be
    increasing) of the planes with z_i < z_source, and ``ratios`` an array of shape
    (n_active + 1, n_active) with ``ratios[j, i] = D_ij / D_j`` for i < j (row ``n_active`` is the
    source: D_is / D_s, the lens efficiency of plane i), zero elsewhere.
    """
    z = np.asarray(z_planes, dtype=float)
    if z.ndim != 1 or z.size == 0:
        raise InputError("z_planes must be a non-empty 1-D sequence of plane redshifts")
    if np.any(np.diff(z) <= 0):
        raise InputError(f"plane redshifts must be strictly increasing, got {z.tolist()}")
    active = [i for i in range(z.size) if z[i] < z_source]
    za = [float(z[i]) for i in active] + [float(z_source)]
    n = len(active)
    ratios = np.zeros((n + 1, max(n, 1)))
    for j in range(1, n + 1):
        dj = float(cosmology.angular_diameter_distance_mpc(za[j]))
        for i in range(j):
            dij = float(cosmology.angular_diameter_distance_z1z2_mpc(za[i], za[j]))
            ratios[j, i] = dij / dj
    return active, ratios[:, :n] if n else ratios[:, :0]


def trace_with_ratios(x, y, deflection_fns: Sequence[Callable], ratios):
    """The recursion for the planes in front of the source, given their distance ratios.

    ``deflection_fns`` are the active planes' deflections (nearest first) and ``ratios`` the
    (n + 1, n) array of :func:`plane_distance_ratios` (NumPy or JAX: it may be a traced argument,
    so one compiled function serves every source redshift), or an array (..., n + 1, n) of one
    such matrix per point (broadcast against ``x``, ``y``): ``ratios[..., j, i]`` multiplies plane
    i's deflection on the way to plane j. A plane behind a source may be kept in the list with
    zero ratios towards that source. Returns ``(beta_x, beta_y)``.
    """
    x1 = jnp.asarray(x, dtype=jnp.float64)
    y1 = jnp.asarray(y, dtype=jnp.float64)
    n = len(deflection_fns)
    alphas = []
    tx, ty = x1, y1
    for j in range(n + 1):
        if j > 0:
            tx = x1 - sum(ratios[..., j, i] * alphas[i][0] for i in range(j))
            ty = y1 - sum(ratios[..., j, i] * alphas[i][1] for i in range(j))
        if j < n:
            alphas.append(deflection_fns[j](tx, ty))
    return tx, ty


def trace_planes(x, y, z_planes: Sequence[float], deflection_fns: Sequence[Callable], z_source: float,
                 cosmology: Cosmology):
    """Source-plane positions by the recursive multi-plane lens equation (module docstring).

    ``deflection_fns[i](x, y) -> (ax, ay)`` is plane i's deflection for D_LS/D_S = 1, in the same
    (any) Cartesian angular frame as ``x, y``; ``z_planes`` increasing. Returns ``(beta_x, beta_y)``.
    """
    if len(deflection_fns) != len(z_planes):
        raise InputError(f"{len(deflection_fns)} deflection functions for {len(z_planes)} planes")
    active, ratios = plane_distance_ratios(z_planes, z_source, cosmology)
    return trace_with_ratios(x, y, [deflection_fns[i] for i in active], ratios)


def _same_frame(f1, f2, tol_deg: float = 1e-9) -> bool:
    return abs(f1.ra0_deg - f2.ra0_deg) <= tol_deg and abs(f1.dec0_deg - f2.dec0_deg) <= tol_deg


class MultiPlaneLens:
    """Several lens planes (each a ``LensModel``) traced with the recursive lens equation.

    Parameters
    ----------
    planes:
        ``LensModel`` objects, one per redshift (distinct ``z_lens``; sorted here). All must share
        one sky frame (same reference RA/Dec), since positions pass between them unchanged.
    name:
        Model name (default: the planes' names joined with ``+``).
    main_plane:
        Index (into the planes sorted by redshift) of the plane whose ``z_lens`` the model reports
        as its own (default 0, the nearest plane: the cluster).
    cosmology:
        Cosmology for the distance ratios when ``source_positions`` gets none (default: Planck 2015).
    """

    #: several planes: slow to evaluate, worth tabulating (:func:`~hilens_infer.lens.base.is_slow`)
    slow_to_evaluate = True

    def __init__(self, planes: Sequence, name: str | None = None, main_plane: int = 0,
                 cosmology: Cosmology | None = None):
        planes = list(planes)
        if not planes:
            raise InputError("MultiPlaneLens needs at least one plane")
        for i, p in enumerate(planes):
            for attr in ("z_lens", "frame", "deflection_arcsec"):
                if not hasattr(p, attr):
                    raise InputError(f"plane {i} ({type(p).__name__}) is not a LensModel: it has no {attr!r}")
        planes.sort(key=lambda p: float(p.z_lens))
        zs = [float(p.z_lens) for p in planes]
        if any(b <= a for a, b in zip(zs, zs[1:])):
            raise InputError(f"lens planes must have distinct redshifts, got {zs}: merge potentials of one "
                             f"redshift into one plane")
        for i, p in enumerate(planes[1:], start=1):
            if not _same_frame(p.frame, planes[0].frame):
                raise InputError(f"plane {i} (z={zs[i]}) has frame {p.frame}, plane 0 has {planes[0].frame}: "
                                 f"all planes must share one reference point")
        if not (0 <= int(main_plane) < len(planes)):
            raise InputError(f"main_plane must lie in [0, {len(planes) - 1}], got {main_plane!r}")
        self.planes = planes
        self.z_planes = zs
        self.main_plane = int(main_plane)
        self.z_lens = zs[self.main_plane]
        self.frame = planes[0].frame
        self.cosmology = cosmology
        self.name = name or "+".join(str(getattr(p, "name", f"plane{i}")) for i, p in enumerate(planes))

    # ---- LensModel ---------------------------------------------------------------------
    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """The deflection of the single plane (D_LS/D_S = 1); ambiguous with several planes (raises)."""
        if len(self.planes) == 1:
            return self.planes[0].deflection_arcsec(x_arcsec, y_arcsec)
        raise InputError(
            f"{self.name}: a {len(self.planes)}-plane lens (z = {self.z_planes}) has no single deflection map; "
            "use source_positions(x, y, z_source), effective_deflection_arcsec(x, y, z_source) or "
            "planes[i].deflection_arcsec(x, y)")

    def _cosmo(self, cosmology):
        return cosmology or self.cosmology or default_cosmology()

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """Source-plane positions (arcsec, frame offsets) by the recursive multi-plane equation."""
        z_source = float(z_source)
        check_source_behind(self.z_planes[0], z_source)
        return trace_planes(x_arcsec, y_arcsec, self.z_planes, [p.deflection_arcsec for p in self.planes],
                            z_source, self._cosmo(cosmology))

    def effective_deflection_arcsec(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """(theta - beta) / (D_LS/D_S of the main plane) for one source redshift (arcsec).

        With it, beta = theta - (D_LS/D_S)_main * alpha_eff reproduces the multi-plane source
        positions for that ``z_source`` exactly: the single-plane map equivalent to this model,
        e.g. to export it as an HFF-style deflection map for that source redshift.
        """
        cosmo = self._cosmo(cosmology)
        eff = float(cosmo.lens_efficiency(self.z_lens, float(z_source)))
        if eff <= 0:
            raise InputError(f"z_source={z_source!r} must lie behind the main plane z={self.z_lens}")
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        bx, by = self.source_positions(x, y, z_source, cosmo)
        return (x - bx) / eff, (y - by) / eff

    def footprint(self):
        """Intersection of the planes' footprints, or None if every plane is defined everywhere."""
        boxes = [model_footprint(p) for p in self.planes]
        boxes = [b for b in boxes if b is not None]
        if not boxes:
            return None
        b = np.asarray(boxes, dtype=float)
        return (float(b[:, 0].max()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].min()))

    def fingerprint(self) -> dict:
        """Canonical description of the numbers (cache keys, ``lens/cache.py``): the planes' fingerprints, the
        main plane and the cosmology of the distance ratios."""
        return {"type": "MultiPlaneLens", "planes": [model_fingerprint(p) for p in self.planes],
                "main_plane": self.main_plane, "cosmology": cosmology_fingerprint(self.cosmology)}

    def __repr__(self):
        return f"MultiPlaneLens(name={self.name!r}, z_planes={self.z_planes}, main_plane={self.main_plane})"
