"""One lens plane: the stacked, jitted evaluation of a plane's potentials in Lenstool coordinates.

:class:`LenstoolPlane` (the potentials of one redshift as a ``LensModel``), the pure evaluation
functions it compiles (``_plane_deflection`` and its chunking, the circular dPIE, the multi-plane
``_beta_all`` / Jacobian / internal-frame wrappers that :class:`~hilens_infer.lens.lenstool.LenstoolModel`
calls).

Evaluation (``LenstoolPlane.deflection_lt``, used by every method): one jitted function per plane
with the parameters as arguments (realisations reuse the compilation); points in chunks of
:data:`_POINT_CHUNK` (``lax.map``), ``lax.scan`` over potentials, the elliptical dPIE evaluated with
a vectorisable ln(|P|^2/|Q|^2) (:func:`~hilens_infer.lens.profiles.log_ratio`, custom JVP) and atan2 (:func:`~hilens_infer.lens.profiles.atan2_vec`)
instead of XLA's scalar float64 ``log``/``atan2`` calls, and its shared intermediates materialised
once per potential (see :func:`~hilens_infer.lens.profiles.dpie_deflection_prepared`). Results equal the
:mod:`~hilens_infer.lens.profiles` kernels to < 1e-12 relative (measured <= 6e-13, for a plane
whose total deflection is 2000 x smaller than its potentials'; ~1e-14 elsewhere), derivatives
included; ``benchmarks/lenstool_eval.py`` times it (Abell 2744, 258 potentials, 1500^2 points).
"""
from __future__ import annotations

from functools import partial
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ...cosmology import Cosmology
from ...errors import InputError
from ...sky import SkyFrame
from .. import profiles as _prof
from ..base import check_source_behind
from ..multiplane import trace_with_ratios
from .frame import internal_to_lt, lt_to_internal
from .potentials import LenstoolPotential, potential_fingerprint

# =============================================================================================
# one lens plane: stacked, jitted evaluation in Lenstool coordinates
# =============================================================================================
#: points per evaluation chunk (``jax.lax.map`` over chunks): XLA materialises ~13 temporaries of
#: 8 B x chunk per potential, which then stay in cache (0.5 MB each), and splits each loop fusion of
#: >= 32768 points over two threads; larger grids cost no more memory. Chunk sizes from 4096 to
#: 262144 measured within 10 % of each other on the 2-core machine.
_POINT_CHUNK = 1 << 16


# the elliptical dPIE kernel and its vectorised log/atan2 live in lens/profiles.py (one implementation)
_dpie_elliptical = _prof.dpie_deflection_prepared


def _dpie_circular(x, y, p):
    """Circular dPIE (Lenstool eps <= 2e-4), one division: b0 s/(s-a) R (B - A)/(A B) along R.

    A = sqrt(a^2 + R^2) + a, B = sqrt(s^2 + R^2) + s: the same value as
    :func:`~hilens_infer.lens.profiles.dpie_deflection_circular`'s 1/A - 1/B (Eliasdottir et al. 2007,
    Eq. A23 as in Lenstool e_grad.c); 0 at the centre.
    """
    dx = x - p["x0"]
    dy = y - p["y0"]
    u = dx * dx + dy * dy
    ok = u > 0
    us = jnp.where(ok, u, 1.0)
    A = jnp.sqrt(us + p["a2"]) + p["a"]
    B = jnp.sqrt(us + p["s2"]) + p["s"]
    t = jnp.where(ok, p["k"] * ((B - A) / (A * B)), 0.0)
    return t * dx, t * dy


def _circular_prepare(x0, y0, b0, a, s):
    return {"x0": x0, "y0": y0, "a": a, "s": s, "a2": a * a, "s2": s * s, "k": b0 * s / (s - a)}


def _plane_chunk(consts: dict, x, y):
    """Sum over a plane's potentials at 1-D Lenstool positions: ``lax.scan`` over potentials, one per step.

    One potential at a time over all points of the chunk is what XLA's CPU backend fuses best
    (measured against blocks of 4-32 potentials per step, broadcast or unrolled: those were 1.3-2x
    slower); the per-potential constants are prepared once, outside the scan.
    """
    ax = jnp.zeros_like(x)
    ay = jnp.zeros_like(y)
    # 1.0 that XLA cannot constant-fold (it depends on the data; x - x = 0 for finite x): see _dpie_elliptical
    one = 1.0 + jnp.where(jnp.isfinite(x[0]), x[0] - x[0], 0.0)
    if "ell" in consts:
        pre = _prof.dpie_prepare(*consts["ell"])

        def body(carry, p):
            gx, gy = _dpie_elliptical(x, y, p, one)
            return (carry[0] + gx, carry[1] + gy), None

        (ax, ay), _ = jax.lax.scan(body, (ax, ay), pre)
    if "cir" in consts:
        prc = _circular_prepare(*consts["cir"])

        def bodyc(carry, p):
            gx, gy = _dpie_circular(x, y, p)
            return (carry[0] + gx, carry[1] + gy), None

        (ax, ay), _ = jax.lax.scan(bodyc, (ax, ay), prc)
    if "shear" in consts:
        gx, gy = _prof.shear_deflection(x[None, :], y[None, :], *consts["shear"])
        ax = ax + gx.sum(0)
        ay = ay + gy.sum(0)
    return ax, ay


def _plane_deflection(consts: dict, x, y):
    """Sum of a plane's potentials at Lenstool positions; ``consts`` from :meth:`LenstoolPlane._build`.

    The parameters are an argument (not closed over), so one compiled function serves every
    model and realisation with the same numbers of potentials per group. Points are flattened
    and, beyond :data:`_POINT_CHUNK`, evaluated in chunks with ``jax.lax.map`` (memory stays at a
    few tens of MB whatever the grid; the last chunk is padded).
    """
    x = jnp.asarray(x, dtype=jnp.float64)
    y = jnp.asarray(y, dtype=jnp.float64)
    shape = jnp.broadcast_shapes(x.shape, y.shape)
    xf = jnp.broadcast_to(x, shape).reshape(-1)
    yf = jnp.broadcast_to(y, shape).reshape(-1)
    n = xf.shape[0]
    if n <= _POINT_CHUNK:
        ax, ay = _plane_chunk(consts, xf, yf)
    else:
        nch = -(-n // _POINT_CHUNK)
        size = -(-(-(-n // nch)) // 128) * 128          # equal chunks (multiple of 128): little padding
        pad = nch * size - n
        xc = jnp.pad(xf, (0, pad), mode="edge").reshape(nch, size)
        yc = jnp.pad(yf, (0, pad), mode="edge").reshape(nch, size)
        ax, ay = jax.lax.map(lambda v: _plane_chunk(consts, v[0], v[1]), (xc, yc))
        ax = ax.reshape(-1)[:n]
        ay = ay.reshape(-1)[:n]
    return ax.reshape(shape), ay.reshape(shape)


_plane_deflection_jit = jax.jit(_plane_deflection)


def _beta_all(consts_list, x, y, ratios):
    fns = [(lambda a, b, c=c: _plane_deflection(c, a, b)) for c in consts_list]
    return trace_with_ratios(x, y, fns, ratios)


beta_all_jit = jax.jit(_beta_all)


def _beta_point(v, r, consts_list):
    bx, by = _beta_all(consts_list, v[0], v[1], r)
    return jnp.stack([bx, by])


jac_all_jit = jax.jit(jax.vmap(jax.jacfwd(_beta_point), in_axes=(0, 0, None)))


@partial(jax.jit, static_argnums=(4, 5))
def source_positions_internal(consts_list, x, y, ratios, ra0: float, dec0: float):
    """Internal offsets -> Lenstool coordinates -> lens equation -> internal offsets, one compiled function."""
    xl, yl = internal_to_lt(x, y, ra0, dec0)
    bx, by = _beta_all(consts_list, xl, yl, ratios)
    return lt_to_internal(bx, by, ra0, dec0)


@partial(jax.jit, static_argnums=(3, 4))
def _deflection_internal(consts, x, y, ra0: float, dec0: float):
    """Lenstool-frame deflection at internal offsets, transformed with the map's exact local Jacobian."""
    xl, yl = internal_to_lt(x, y, ra0, dec0)
    ax, ay = _plane_deflection(consts, xl, yl)
    # J = d(internal)/d(lt) at (xl, yl), applied to (ax, ay) as a forward-mode tangent
    _, (ex, ey) = jax.jvp(lambda a, b: lt_to_internal(a, b, ra0, dec0), (xl, yl), (ax, ay))
    return ex, ey


class LenstoolPlane:
    """The potentials of one redshift, as a ``LensModel`` (internal frame) with exact Lenstool evaluation.

    :meth:`deflection_lt` is the jitted sum of all its potentials in Lenstool coordinates
    (elliptical dPIEs, circular dPIEs and shears in three vectorised groups; D_LS/D_S = 1).
    """

    def __init__(self, potentials: Sequence[LenstoolPotential], frame: SkyFrame, name: str = "",
                 cosmology: Cosmology | None = None):
        self.potentials = list(potentials)
        if not self.potentials:
            raise InputError("a lens plane needs at least one potential")
        self.z_lens = float(self.potentials[0].z_lens)
        self.frame = frame
        self.name = name or f"plane z={self.z_lens:g}"
        self.cosmology = cosmology
        self._build()

    def _build(self):
        dp = [p for p in self.potentials if p.profil == 81 and p.v_disp_kms > 0]
        ell = [p for p in dp if p.eps > _prof.DPIE_CIRCULAR_EPS]
        cir = [p for p in dp if p.eps <= _prof.DPIE_CIRCULAR_EPS]
        sh = [p for p in self.potentials if p.profil == 14 and p.emass != 0.0]
        self.n_elliptical, self.n_circular, self.n_shear = len(ell), len(cir), len(sh)
        consts = {}
        if ell:     # (n,) arrays: x0, y0, b0, eps, phi (rad), core, cut
            consts["ell"] = (np.array([p.x_arcsec for p in ell]), np.array([p.y_arcsec for p in ell]),
                             np.array([p.b0_arcsec for p in ell]), np.array([p.eps for p in ell]),
                             np.radians([p.theta_deg for p in ell]), np.array([p.rc_arcsec for p in ell]),
                             np.array([p.rcut_arcsec for p in ell]))
        if cir:     # (n,) arrays: x0, y0, b0, core, cut
            consts["cir"] = (np.array([p.x_arcsec for p in cir]), np.array([p.y_arcsec for p in cir]),
                             np.array([p.b0_arcsec for p in cir]), np.array([p.rc_arcsec for p in cir]),
                             np.array([p.rcut_arcsec for p in cir]))
        if sh:
            g = np.array([p.emass for p in sh])
            th = np.radians([p.theta_deg for p in sh])
            consts["shear"] = (np.array([p.x_arcsec for p in sh])[:, None], np.array([p.y_arcsec for p in sh])[:, None],
                               (g * np.cos(2 * th))[:, None], (g * np.sin(2 * th))[:, None])
        self._consts = consts

    def deflection_lt(self, x_lt, y_lt):
        """Summed deflection (arcsec, D_LS/D_S = 1) at Lenstool-coordinate positions (jitted)."""
        return _plane_deflection_jit(self._consts, x_lt, y_lt)

    # ---- LensModel -------------------------------------------------------------------------
    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """Deflection (East, North) in arcsec for D_LS/D_S = 1 at internal offsets (exact local Jacobian)."""
        return _deflection_internal(self._consts, x_arcsec, y_arcsec, self.frame.ra0_deg, self.frame.dec0_deg)

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """Single-plane source positions (internal frame), Lenstool evaluation (module docstring)."""
        z_source = float(z_source)
        check_source_behind(self.z_lens, z_source)
        cosmo = cosmology or self.cosmology
        if cosmo is None:
            raise InputError(f"{self.name}: pass a cosmology (the plane has none of its own)")
        eff = float(cosmo.lens_efficiency(self.z_lens, z_source))
        return source_positions_internal([self._consts], x_arcsec, y_arcsec, jnp.asarray([[0.0], [eff]]),
                                          self.frame.ra0_deg, self.frame.dec0_deg)

    def footprint(self):
        """None: a parametric model is defined everywhere."""
        return None

    def fingerprint(self) -> dict:
        """Canonical description of what this plane evaluates (for cache keys; see ``lens/cache.py``).

        The numbers that enter the deflection (profile, redshift, centre, ellipticity, angle, radii,
        v_disp of every potential, in file order) and the frame; not the name, path or magnitudes.
        """
        return {"type": "LenstoolPlane", "z_lens": self.z_lens,
                "frame": [float(self.frame.ra0_deg), float(self.frame.dec0_deg)],
                "potentials": [potential_fingerprint(p) for p in self.potentials]}

    def __repr__(self):
        return (f"LenstoolPlane(z={self.z_lens}, {len(self.potentials)} potentials: {self.n_elliptical} elliptical "
                f"dPIE, {self.n_circular} circular dPIE, {self.n_shear} shear)")
