"""The model: :class:`LenstoolModel` and building it from a ``.par`` file.

:class:`LenstoolModel` (the potentials grouped into :class:`~hilens_infer.lens.lenstool.plane.LenstoolPlane`
planes, traced with the multi-plane lens equation, as a ``LensModel`` in the internal frame, with
evaluation in Lenstool coordinates and MCMC realisations), :func:`read_lenstool` and
:func:`load_lens_model` (``best.par``, ``best.par#k``).
The conventions of the coordinates, potentials and cosmology are in the
docstrings of ``frame`` and ``potentials``.

Conventions
-----------
* **Which cosmology traces rays**: ``source_positions(x, y, z_source, cosmology=None)`` uses the
  **model's** cosmology when ``cosmology`` is None, which reproduces Lenstool. The project's
  science layer (METHOD.md: Planck 2015) must pass ``Cosmology.planck15()`` explicitly; only the
  distance ratios (D_LS/D_S, and D_ij/D_j between planes) change then, the potentials stay as
  fitted (in arcsec). The size of that change, measured in ``tests/lens/test_lenstool.py``
  (``test_planck15_versus_model_cosmology``) for Abell 370 (z_l = 0.375, model H0 = 70,
  Om = 0.3): D_LS/D_S drops by 0.24 % at z_s = 0.725, 0.23 % at 1.06, 0.19 % at 3 and 0.17 % at
  6; the point magnification of the five Great Arc images (system 2, z = 0.725) changes by
  -4.6 % to +9.2 % (those images lie next to the critical curve), that of the triple image of
  system 6 (z = 1.06) by < 0.6 %.
* **Several lens planes**: potentials are grouped by ``z_lens``; each group is a lens plane
  (:class:`LenstoolPlane`), and rays are traced with the recursive multi-plane equation
  (:mod:`hilens_infer.lens.multiplane`). Planes at or behind the source do not act (as
  Lenstool's ``e_grad_gal`` skips clumps with z_lens >= z_image). Abell 370 (CATS v4) puts the
  30 members of the ``galsort_z1Group.cat`` group at z = 1.05: a single-plane evaluation (all
  at z = 0.375) misses ``chires.dat`` by up to 9 % (rmss) and 14 % (rmsi) for the systems behind
  z = 1.05, the multi-plane one reproduces it to < 2 %.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ... import random as hrandom
from ...cosmology import Cosmology
from ...errors import FileFormatError, InputError
from ...sky import SkyFrame
from ..base import check_source_behind, cosmology_fingerprint
from ..multiplane import MultiPlaneLens
from .frame import internal_to_lt, kpc_function, lt_to_internal, par_reference, lenstool_cosmology, radec_to_lenstool
from .par import ParFile, entry_value, z_m_limits, read_par
from .plane import LenstoolPlane, beta_all_jit, jac_all_jit, source_positions_internal
from .potentials import TOL_Z, LenstoolPotential, build_potential, potential_fingerprint
from .potfile import potfile_potentials
from .realisations import RealisationSource

def _cosmo_key(cosmo: Cosmology) -> str:
    return repr(cosmo.astropy_cosmology)      # astropy's repr lists every parameter


# =============================================================================================
# the model
# =============================================================================================
class LenstoolModel:
    """A Lenstool model as a ``LensModel`` (internal frame, x East, y North, TAN at the reference).

    Attributes: ``name``, ``z_lens`` (the redshift of the first potential, Lenstool's lens[0]),
    ``frame``, ``cosmology`` (the file's), ``potentials`` (:class:`LenstoolPotential`, file order),
    ``planes`` (:class:`LenstoolPlane`, by redshift), ``z_planes``, ``system_redshifts`` (optimised
    image-system redshifts from ``z_m_limit`` lines, by system root such as ``"8."``), ``path``,
    ``metadata`` (reference, cosmology, grid, unknown-key blocks, warnings, realisation info).
    See the module docstring for the conventions and the choice of cosmology.
    """

    #: ``source_positions`` runs module-level compiled kernels with the potentials as arguments, so callers
    #: need not wrap it in ``jax.jit`` (raytrace.imagefinding evaluates it directly: no per-redshift compile)
    source_positions_compiled = True
    #: hundreds of potentials, possibly several planes: worth tabulating (:func:`~hilens_infer.lens.base.is_slow`)
    slow_to_evaluate = True

    def __init__(self, potentials: Sequence[LenstoolPotential], frame: SkyFrame, cosmology: Cosmology,
                 name: str = "lenstool", path: str | None = None, metadata: dict | None = None,
                 system_redshifts: Mapping[str, float] | None = None, parfile: ParFile | None = None):
        self.potentials = list(potentials)
        if not self.potentials:
            raise InputError("a Lenstool model needs at least one potential")
        self.frame = frame
        self.cosmology = cosmology
        self.name = name
        self.path = path
        self.metadata = dict(metadata or {})
        self.system_redshifts = dict(system_redshifts or {})
        self.parfile = parfile
        self.z_lens = float(self.potentials[0].z_lens)
        groups: dict = {}
        for p in self.potentials:
            key = next((k for k in groups if abs(k - p.z_lens) <= TOL_Z), p.z_lens)
            groups.setdefault(key, []).append(p)
        self.planes = [LenstoolPlane(groups[k], frame, name=f"{name} z={k:g}", cosmology=cosmology)
                       for k in sorted(groups)]
        self.z_planes = [pl.z_lens for pl in self.planes]
        self.multiplane = MultiPlaneLens(self.planes, name=name, cosmology=cosmology,
                                         main_plane=int(np.argmin([abs(z - self.z_lens) for z in self.z_planes])))
        self._bayes = None
        self._ratio_cache: dict = {}

    # ---- coordinates ---------------------------------------------------------------------
    @property
    def reference(self) -> tuple:
        return (self.frame.ra0_deg, self.frame.dec0_deg)

    def to_lenstool(self, x_arcsec, y_arcsec):
        """Internal offsets (x East, y North) -> Lenstool coordinates (x West, y North), exact."""
        return internal_to_lt(x_arcsec, y_arcsec, *self.reference)

    def from_lenstool(self, x_lt, y_lt):
        """Lenstool coordinates -> internal offsets, exact."""
        return lt_to_internal(x_lt, y_lt, *self.reference)

    def radec_to_lenstool(self, ra_deg, dec_deg):
        """RA/Dec (deg) -> Lenstool coordinates of this model (NumPy)."""
        return radec_to_lenstool(ra_deg, dec_deg, *self.reference)

    # ---- evaluation in Lenstool coordinates -----------------------------------------------
    def _cosmo(self, cosmology):
        return cosmology if cosmology is not None else self.cosmology

    def _ratio_matrix(self, z_source: float, cosmology) -> np.ndarray:
        """(P+1, P) distance ratios over ALL P planes for one source: D_ij/D_j between planes, and
        D_is/D_s in the last row (0 for planes at or behind the source, which then do not act)."""
        z_source = float(z_source)
        check_source_behind(self.z_planes[0], z_source)
        cosmo = self._cosmo(cosmology)
        key = (z_source, _cosmo_key(cosmo))
        r = self._ratio_cache.get(key)
        if r is None:
            P = len(self.z_planes)
            r = np.zeros((P + 1, P))
            for j in range(1, P):
                dj = float(cosmo.angular_diameter_distance_mpc(self.z_planes[j]))
                for i in range(j):
                    r[j, i] = float(cosmo.angular_diameter_distance_z1z2_mpc(self.z_planes[i], self.z_planes[j])) / dj
            ds = float(cosmo.angular_diameter_distance_mpc(z_source))
            for i, zi in enumerate(self.z_planes):
                if zi < z_source:
                    r[P, i] = float(cosmo.angular_diameter_distance_z1z2_mpc(zi, z_source)) / ds
            self._ratio_cache[key] = r
        return r

    def _ratio_matrices(self, z_sources, cosmology) -> np.ndarray:
        zs = np.asarray(z_sources, dtype=float)
        out = np.empty(zs.shape + (len(self.z_planes) + 1, len(self.z_planes)))
        for z in np.unique(zs):
            out[zs == z] = self._ratio_matrix(float(z), cosmology)
        return out

    @property
    def _consts(self) -> list:
        return [pl._consts for pl in self.planes]

    def source_positions_lenstool(self, x_lt, y_lt, z_source, cosmology: Cosmology | None = None):
        """Source positions in Lenstool coordinates of Lenstool-coordinate image positions (exact Lenstool).

        ``z_source`` a float, or (NumPy, concrete) one redshift per point, broadcast against x, y.
        """
        x = jnp.asarray(x_lt, dtype=jnp.float64)
        y = jnp.asarray(y_lt, dtype=jnp.float64)
        if np.ndim(z_source) == 0:
            r = jnp.asarray(self._ratio_matrix(float(z_source), cosmology))
        else:
            shape = jnp.broadcast_shapes(x.shape, y.shape, np.shape(z_source))
            x, y = jnp.broadcast_to(x, shape), jnp.broadcast_to(y, shape)
            r = jnp.asarray(self._ratio_matrices(np.broadcast_to(z_source, shape), cosmology))
        return beta_all_jit(self._consts, x, y, r)

    def jacobian_lenstool(self, x_lt, y_lt, z_source, cosmology: Cosmology | None = None):
        """d beta / d theta (shape (..., 2, 2)) in Lenstool coordinates at image positions (autodiff).

        ``z_source`` a float or one redshift per point (as :meth:`source_positions_lenstool`).
        """
        x = np.asarray(x_lt, dtype=float)
        y = np.asarray(y_lt, dtype=float)
        shape = np.broadcast_shapes(x.shape, y.shape, np.shape(z_source))
        zs = np.broadcast_to(np.asarray(z_source, dtype=float), shape).ravel()
        r = self._ratio_matrices(zs, cosmology)
        pts = np.stack([np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel()], axis=1)
        J = jac_all_jit(jnp.asarray(pts), jnp.asarray(r), self._consts)
        return J.reshape(shape + (2, 2))

    def magnification_lenstool(self, x_lt, y_lt, z_source, cosmology: Cosmology | None = None):
        """Signed point magnification 1/det(d beta/d theta) at Lenstool-coordinate positions (NumPy)."""
        J = np.asarray(self.jacobian_lenstool(x_lt, y_lt, z_source, cosmology))
        det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        with np.errstate(divide="ignore"):
            return 1.0 / det

    # ---- LensModel -----------------------------------------------------------------------
    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """Deflection (East, North) for D_LS/D_S = 1 in the internal frame (single-plane models only).

        A model with several lens planes (Abell 370) has no source-independent deflection map:
        this raises (see :class:`~hilens_infer.lens.multiplane.MultiPlaneLens`); use
        :meth:`source_positions`, :meth:`effective_deflection_arcsec` or ``planes[i].deflection_arcsec``.
        """
        if len(self.planes) > 1:
            return self.multiplane.deflection_arcsec(x_arcsec, y_arcsec)
        return self.planes[0].deflection_arcsec(x_arcsec, y_arcsec)

    def effective_deflection_arcsec(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """(theta - beta) / (D_LS/D_S of the main plane) for one source redshift (arcsec, internal frame)."""
        cosmo = self._cosmo(cosmology)
        eff = float(cosmo.lens_efficiency(self.z_lens, float(z_source)))
        if eff <= 0:
            raise InputError(f"z_source={z_source!r} must lie behind z_lens={self.z_lens}")
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        bx, by = self.source_positions(x, y, z_source, cosmo)
        return (x - bx) / eff, (y - by) / eff

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """Source-plane positions (arcsec, internal frame) for a source at ``z_source``.

        ``cosmology=None`` uses the MODEL's cosmology (reproduces Lenstool); the science layer
        passes Planck 2015 explicitly (module docstring). Multi-plane models use the recursive
        lens equation. jit/vmap/grad-able in the positions.
        """
        r = jnp.asarray(self._ratio_matrix(float(z_source), cosmology))
        return source_positions_internal(self._consts, x_arcsec, y_arcsec, r, *self.reference)

    def footprint(self):
        """None: the model is defined everywhere (its ``champ`` is kept in ``metadata``)."""
        return None

    def field_box(self):
        """(xmin, xmax, ymin, ymax) arcsec (x East, y North) of the model's ``champ`` block, or None without one.

        Lenstool's ``champ`` gives ``xmin xmax ymin ymax`` in its own coordinates (+x West), or
        ``dmax`` (half width); the East axis is x_internal = -x_lenstool (to < 0.01" over an HST field).
        """
        ch = (self.metadata.get("other_blocks") or {}).get("champ")
        if ch:
            d = ch[0]
            try:
                if all(k in d for k in ("xmin", "xmax", "ymin", "ymax")):
                    xmin, xmax, ymin, ymax = (float(str(d[k]).split()[0]) for k in ("xmin", "xmax", "ymin", "ymax"))
                    if xmin < xmax and ymin < ymax:
                        return (-xmax, -xmin, ymin, ymax)
                if "dmax" in d:
                    r = float(str(d["dmax"]).split()[0])
                    if r > 0:
                        return (-r, r, -r, r)
            except ValueError:
                pass
        return None

    def fingerprint(self) -> dict:
        """Canonical description of the model's numbers (for cache keys; see ``lens/cache.py``).

        Frame (reference RA/Dec, deg), the model's cosmology (its parameters), the lens planes
        (redshifts, main plane) and every potential's evaluated parameters (file order). Name, path,
        metadata and realisation bookkeeping are left out: two models with the same numbers give
        the same fingerprint.
        """
        return {"type": "LenstoolModel", "frame": [float(self.frame.ra0_deg), float(self.frame.dec0_deg)],
                "cosmology": cosmology_fingerprint(self.cosmology), "z_lens": self.z_lens,
                "z_planes": [float(z) for z in self.z_planes], "main_plane": self.multiplane.main_plane,
                "planes": [[potential_fingerprint(p) for p in pl.potentials] for pl in self.planes]}

    # ---- realisations ----------------------------------------------------------------------
    def _bayes_samples(self):
        if self._bayes is None:
            self._bayes = RealisationSource.discover(self)
            self._note_realisations()
        return self._bayes

    def _note_realisations(self):
        src = self._bayes
        n = 0 if src is None else src.samples.n
        d = {"n": n, "file": None if src is None else src.samples.path,
             "bestopt": None if src is None else src.bestopt_path}
        if n == 0:
            d["note"] = f"best model only: {self._bayes_note()}"
        elif n < 10:
            d["note"] = f"only {n} MCMC samples"
        self.metadata["realisations"] = d
        return d

    @property
    def n_realisations(self) -> int:
        """Number of MCMC samples available (0 if there is no bayes.dat / bayestot.dat next to the file)."""
        src = self._bayes_samples()
        return 0 if src is None else src.samples.n

    def attach_bayes(self, bayes_path, bestopt_path=None) -> "LenstoolModel":
        """Use these bayes.dat and bestopt.par files for realisations (checked against each other)."""
        self._bayes = RealisationSource.load(self, Path(bayes_path),
                                              Path(bestopt_path) if bestopt_path else None)
        self._note_realisations()
        return self

    def realisation(self, k: int) -> "LenstoolModel":
        """The k-th MCMC sample (0-based row of bayes.dat) as a lens model.

        Without samples (``n_realisations == 0``) only the best model exists: k = 0 returns it with
        the fallback noted in ``metadata['realisation']``; other k raise.
        """
        src = self._bayes_samples()
        n = 0 if src is None else src.samples.n
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise InputError(f"realisation index must be an integer, got {k!r}")
        k = int(k)
        if n == 0:
            if k == 0:
                return self._best_fallback()
            raise InputError(f"{self.name}: no MCMC samples ({self._bayes_note()}); only realisation 0 "
                             f"(the best model) exists, got {k}")
        if not (0 <= k < n):
            raise InputError(f"realisation index must lie in [0, {n - 1}] ({n} samples in "
                             f"{src.samples.path}), got {k}")
        return src.model_for(k)

    def random_realisations(self, n: int, key=0) -> list:
        """A seeded random subset (without replacement) of ``n`` realisations.

        ``key`` is a JAX PRNG key or an integer seed (same seed = same subset). Without samples,
        returns ``[best model]`` with the fallback noted in its metadata.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InputError(f"n must be a positive integer, got {n!r}")
        avail = self.n_realisations
        if avail == 0:
            return [self._best_fallback()]
        if n > avail:
            raise InputError(f"asked for {n} realisations but {self._bayes_samples().samples.path} has only "
                             f"{avail} samples")
        if not hasattr(key, "shape"):
            key = hrandom.key(int(key))
        idx = np.asarray(jax.random.choice(key, avail, shape=(int(n),), replace=False))
        return [self.realisation(int(i)) for i in idx]

    def _bayes_note(self) -> str:
        src = self._bayes
        if src is None:
            return "no bayes.dat or bayestot.dat next to the model file"
        return f"{src.samples.path} has no sample rows"

    def _best_fallback(self) -> "LenstoolModel":
        m = self.copy()
        m.metadata["realisation"] = {"index": None, "fallback": f"best model: {self._bayes_note()}"}
        return m

    def copy(self, potentials: Sequence[LenstoolPotential] | None = None, name: str | None = None,
             system_redshifts: Mapping[str, float] | None = None, metadata: dict | None = None) -> "LenstoolModel":
        """A new model with (optionally) other potentials, name, system redshifts or metadata."""
        m = LenstoolModel(potentials if potentials is not None else self.potentials, self.frame, self.cosmology,
                          name=name or self.name, path=self.path,
                          metadata=metadata if metadata is not None else dict(self.metadata),
                          system_redshifts=system_redshifts if system_redshifts is not None else self.system_redshifts,
                          parfile=self.parfile)
        m._bayes = self._bayes
        return m

    # ---- description -----------------------------------------------------------------------
    def describe(self) -> dict:
        """Cluster, reference point, potentials by kind and plane, cosmology, realisations (for ``hilens lens info``)."""
        kinds: dict = {}
        for p in self.potentials:
            kinds[f"{p.profil} ({p.kind})"] = kinds.get(f"{p.profil} ({p.kind})", 0) + 1
        self._bayes_samples()
        real = self._note_realisations()
        return {
            "name": self.name, "path": self.path,
            "reference_ra_deg": self.frame.ra0_deg, "reference_dec_deg": self.frame.dec0_deg,
            "z_lens": self.z_lens, "n_potentials": len(self.potentials), "profiles": kinds,
            "planes": [{"z": pl.z_lens, "n_potentials": len(pl.potentials)} for pl in self.planes],
            "cosmology": self.metadata.get("cosmology", self.cosmology.describe()),
            "system_redshifts": self.system_redshifts,
            "realisations": real,
            "warnings": self.metadata.get("warnings", []),
        }

    def __repr__(self):
        return (f"LenstoolModel({self.name!r}, {len(self.potentials)} potentials, planes z={self.z_planes}, "
                f"ref=({self.frame.ra0_deg}, {self.frame.dec0_deg}))")


# ---- building a model from a file ---------------------------------------------------------
def read_lenstool(path, name: str | None = None) -> LenstoolModel:
    """Read a Lenstool .par file (``best.par``) into a :class:`LenstoolModel` (module docstring)."""
    par = read_par(path)
    return model_from_par(par, name=name)


def model_from_par(par: ParFile, name: str | None = None) -> LenstoolModel:
    """The :class:`LenstoolModel` of a parsed ``.par`` file (its reference, cosmology, potentials and potfiles);
    ``name`` defaults to the file's. A file without a ``reference`` line is a :class:`FileFormatError`."""
    ref, _ = par_reference(par)
    if ref is None:
        raise FileFormatError(par.path, "no 'reference' line in a runmode block: expected "
                                        "'reference 3 RA_deg Dec_deg' (the origin of the relative coordinates)")
    cosmo, cdesc = lenstool_cosmology(par)
    kpc_of = kpc_function(cosmo, par.path)
    pots = [build_potential(par, b, kpc_of, ref) for b in par.blocks_of("potentiel")]
    for b in par.blocks_of("potfile"):
        pots.extend(potfile_potentials(par, b, kpc_of, ref))
    if not pots:
        raise FileFormatError(par.path, "no 'potentiel' block: expected at least one potential")
    names = [p.name for p in pots]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        warn = [f"duplicate potential names {dup[:5]} (realisations address potentials by name)"]
    else:
        warn = []
    zlim = z_m_limits(par)
    sysz = {z["root"]: z["v1"] for z in zlim if z["block"] == 0}
    known = {"potentiel", "runmode", "cosmologie", "grille", "image", "limit", "potfile"}
    other = {}
    for b in par.blocks:
        if b.keyword not in known and not re.fullmatch(r"potfile\d*", b.keyword):
            other.setdefault(b.keyword, []).append(b.as_dict())
    g = par.first("grille")
    n_potfile = len(pots) - len(par.blocks_of("potentiel"))
    meta = {
        "format": "lenstool", "header": par.header, "reference_ra_deg": ref[0], "reference_dec_deg": ref[1],
        "cosmology": dict(cdesc, **cosmo.describe()),
        "cosmologie_block": par.first("cosmologie").as_dict() if par.first("cosmologie") else {},
        "grille": g.as_dict() if g else {},
        "runmode": par.first("runmode").as_dict(),
        "image": [b.as_dict() for b in par.blocks_of("image")],
        "limits": {b.label: b.as_dict() for b in par.blocks_of("limit")},
        "potfile_blocks": [b.as_dict() for b in par.blocks_of("potfile")],
        "n_potfile_clumps": n_potfile,
        "other_blocks": other,
        "z_m_limit": zlim,
        "warnings": list(par.warnings) + warn,
    }
    if g is not None:
        e = g.find("nlentille", "nlens")
        if e is not None:
            n = entry_value(par.path, g, e, 0, int)
            if n != len(pots):
                meta["warnings"].append(f"grille/nlentille = {n} but {len(pots)} potentiel blocks")
    parent = Path(par.path).resolve().parent
    model_name = name or "/".join(x for x in (parent.parent.name, parent.name) if x) or Path(par.path).stem
    return LenstoolModel(pots, SkyFrame(ref[0], ref[1]), cosmo, name=model_name, path=par.path, metadata=meta,
                         system_redshifts=sysz, parfile=par)


def load_lens_model(spec: str) -> LenstoolModel:
    """``best.par`` -> the best model; ``best.par#17`` -> its MCMC realisation 17 (0-based row of bayes.dat)."""
    spec = str(spec).strip()
    if "#" in spec:
        head, _, idx = spec.rpartition("#")
        try:
            k = int(idx)
        except ValueError:
            raise InputError(f"model spec {spec!r}: expected FILE.par or FILE.par#K with an integer K, "
                             f"got {idx!r}") from None
    else:
        head, k = spec, None
    if not Path(head).is_file():
        raise InputError(f"model spec {spec!r}: {head} is not a file")
    model = read_lenstool(head)
    return model if k is None else model.realisation(k)
