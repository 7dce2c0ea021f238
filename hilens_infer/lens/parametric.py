"""Parametric lens models: a sum of analytic components, with the dPIE components stacked for speed.

* :class:`Component` is one analytic profile (kernel units: arcsec, radians; see
  :mod:`hilens_infer.lens.profiles`) at frame offsets (x0, y0) arcsec (x East, y North).
* :class:`ParametricLens` implements :class:`~hilens_infer.lens.base.LensModel`. Its numbers live in
  a pytree (:attr:`ParametricLens.params`) and everything else in a hashable
  :attr:`ParametricLens.structure`, so the one jitted :func:`parametric_deflection` serves every
  lens of the same structure (e.g. all MCMC realisations of a Lenstool model) without recompiling,
  and realisations can be stacked and ``jax.vmap``-ed. The lens itself is a registered pytree, so it
  can be passed to jitted functions as an argument.
* dPIE components are stacked into arrays and evaluated in blocks of 16 components of shape
  (16, 1) against chunks of points of shape (1, 8192): ``jax.lax.map`` over point chunks,
  ``jax.lax.scan`` over component blocks. Temporaries are 16 x 8192 x 8 B = 1 MB (cache-sized;
  XLA materialises ~10 of them per block), whatever the number of components and points: 260
  components x 2.25e6 points run in ~100 MB. (Broadcasting all components against a chunk at once
  was 2-5x slower on CPU: its temporaries fall out of cache.) The components are split into the
  two branches Lenstool uses (elliptical for eps > 2e-4, circular otherwise), decided from the
  concrete eps values when the lens is built.
* :func:`parse_lens_spec` reads the CLI's analytic specs (user units: degrees East of North,
  km/s, Lenstool ellipticity) and :func:`format_lens_spec` writes them back.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..cosmology import Cosmology
from ..errors import InputError
from ..sky import SkyFrame
from ..validate import finite, in_range
from . import profiles as P
from .base import ray_shoot_single_plane, single_plane_efficiency

__all__ = ["Component", "ParametricLens", "LensStructure", "parametric_deflection", "parse_lens_spec",
           "format_lens_spec", "PROFILE_PARAMS", "DEFAULT_CHUNK", "DEFAULT_COMP_BLOCK"]

#: points per chunk of the evaluation (``jax.lax.map`` over chunks)
DEFAULT_CHUNK = 8192
#: dPIE components evaluated together as one (block, chunk) array; blocks are summed with ``lax.scan``
DEFAULT_COMP_BLOCK = 16

#: kernel parameters of each profile, in kernel order (after x, y, x0, y0); see lens/profiles.py
PROFILE_PARAMS: dict[str, tuple[str, ...]] = {
    "point": ("theta_e",),
    "sis": ("theta_e",),
    "sie": ("theta_e", "q", "phi_rad", "s_arcsec"),
    "nfw": ("kappa_s", "r_s_arcsec"),
    "shear": ("gamma1", "gamma2"),
    "sheet": ("kappa",),
    "dpie": ("b0_arcsec", "eps", "phi_rad", "a_arcsec", "s_arcsec"),
}
_OPTIONAL = {"sie": {"s_arcsec": 0.0}}

_KERNELS = {
    "point": (P.point_mass_deflection, P.point_mass_potential, P.point_mass_convergence),
    "sis": (P.sis_deflection, P.sis_potential, P.sis_convergence),
    "sie": (P.sie_deflection, P.sie_potential, P.sie_convergence),
    "nfw": (P.nfw_deflection, P.nfw_potential, P.nfw_convergence),
    "shear": (P.shear_deflection, P.shear_potential, P.shear_convergence),
    "sheet": (P.sheet_deflection, P.sheet_potential, P.sheet_convergence),
    "dpie": (P.dpie_deflection, P.dpie_potential, P.dpie_convergence),
}


def _check_component_params(profile: str, p: dict, label: str) -> None:
    """Physical ranges of kernel parameters; raises InputError naming ``label`` and the parameter."""
    def rng(key, lo=None, hi=None, lo_open=False, hi_open=False, unit=""):
        in_range(f"{label}: {key}", p[key], lo, hi, lo_open=lo_open, hi_open=hi_open, unit=unit)

    if profile in ("point", "sis", "sie"):
        rng("theta_e", 0, None, unit="arcsec")
    if profile == "sie":
        rng("q", 0, 1, lo_open=True)
        rng("s_arcsec", 0, None, unit="arcsec")
    if profile == "nfw":
        rng("kappa_s", 0, None)
        rng("r_s_arcsec", 0, None, lo_open=True, unit="arcsec")
    if profile == "dpie":
        rng("b0_arcsec", 0, None, unit="arcsec")
        rng("eps", 0, 1, hi_open=True)
        rng("a_arcsec", 0, None, unit="arcsec")
        if not p["s_arcsec"] > p["a_arcsec"]:
            raise InputError(f"{label}: s_arcsec (cut radius) must be larger than a_arcsec (core radius), "
                             f"got s={p['s_arcsec']!r}, a={p['a_arcsec']!r}")


@dataclass(frozen=True)
class Component:
    """One analytic mass component in kernel units (see :mod:`hilens_infer.lens.profiles`).

    ``profile`` is one of :data:`PROFILE_PARAMS`; ``params`` maps that profile's kernel parameter
    names to floats (arcsec, radians, dimensionless; strengths for D_LS/D_S = 1; ``phi_rad``
    counter-clockwise from +x = East towards +y = North); ``x0_arcsec, y0_arcsec`` is the centre in
    the lens frame (for shear and sheet only a constant deflection offset).
    """

    profile: str
    params: Mapping[str, float]
    x0_arcsec: float = 0.0
    y0_arcsec: float = 0.0

    def __post_init__(self):
        prof = str(self.profile).lower()
        if prof not in PROFILE_PARAMS:
            raise InputError(f"unknown profile {self.profile!r}; known profiles: {', '.join(sorted(PROFILE_PARAMS))}")
        want = PROFILE_PARAMS[prof]
        label = f"{prof} component"
        p = dict(_OPTIONAL.get(prof, {}))
        for k, v in dict(self.params).items():
            if k not in want:
                raise InputError(f"{label}: unknown parameter {k!r}; expected {', '.join(want)}")
            p[k] = finite(f"{label}: {k}", v)
        missing = [k for k in want if k not in p]
        if missing:
            raise InputError(f"{label}: missing parameter(s) {', '.join(missing)}; expected {', '.join(want)}")
        _check_component_params(prof, p, label)
        object.__setattr__(self, "profile", prof)
        object.__setattr__(self, "params", {k: p[k] for k in want})
        object.__setattr__(self, "x0_arcsec", finite(f"{label}: x0_arcsec", self.x0_arcsec))
        object.__setattr__(self, "y0_arcsec", finite(f"{label}: y0_arcsec", self.y0_arcsec))

    def __hash__(self):
        return hash((self.profile, tuple(self.params.items()), self.x0_arcsec, self.y0_arcsec))

    def _args(self):
        return (self.x0_arcsec, self.y0_arcsec) + tuple(self.params[k] for k in PROFILE_PARAMS[self.profile])

    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """This component's deflection (arcsec, D_LS/D_S = 1) at frame offsets (arcsec)."""
        return _KERNELS[self.profile][0](x_arcsec, y_arcsec, *self._args())

    def potential_arcsec2(self, x_arcsec, y_arcsec):
        """This component's lens potential (arcsec^2, D_LS/D_S = 1)."""
        return _KERNELS[self.profile][1](x_arcsec, y_arcsec, *self._args())

    def convergence(self, x_arcsec, y_arcsec):
        """This component's closed-form convergence (D_LS/D_S = 1; a point mass gives 0 off-centre)."""
        return _KERNELS[self.profile][2](x_arcsec, y_arcsec, *self._args())


# =============================================================================================
# packing components into a pytree + static structure
# =============================================================================================
_DPIE_KEYS = ("x0", "y0", "b0_arcsec", "eps", "phi_rad", "a_arcsec", "s_arcsec")


class LensStructure(NamedTuple):
    """The static (hashable) part of a :class:`ParametricLens`: what is summed, not the numbers.

    ``others``: profile names of the non-dPIE components, in order; ``order``: for each component
    of the original list, (group, index) with group "dpie" (elliptical branch), "dpie_circ"
    (Lenstool's circular branch, eps <= 2e-4) or "other".
    """

    others: tuple
    order: tuple


def _pack(components: Sequence[Component]):
    groups: dict[str, list] = {"dpie": [], "dpie_circ": [], "other": []}
    others, order = [], []
    for c in components:
        if c.profile == "dpie":
            g = "dpie" if c.params["eps"] > P.DPIE_CIRCULAR_EPS else "dpie_circ"
            order.append((g, len(groups[g])))
            groups[g].append(c)
        else:
            order.append(("other", len(groups["other"])))
            groups["other"].append(c)
            others.append(c.profile)
    params: dict[str, Any] = {}
    for g in ("dpie", "dpie_circ"):
        cs = groups[g]
        params[g] = {
            "x0": np.array([c.x0_arcsec for c in cs], dtype=float),
            "y0": np.array([c.y0_arcsec for c in cs], dtype=float),
            **{k: np.array([c.params[k] for c in cs], dtype=float) for k in _DPIE_KEYS[2:]},
        }
    params["other"] = tuple(
        {"x0": np.float64(c.x0_arcsec), "y0": np.float64(c.y0_arcsec),
         **{k: np.float64(v) for k, v in c.params.items()}} for c in groups["other"])
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.float64), params)
    return LensStructure(tuple(others), tuple(order)), params


def _unpack(structure: LensStructure, params) -> tuple[Component, ...]:
    try:
        host = jax.tree_util.tree_map(np.asarray, params)
    except jax.errors.TracerArrayConversionError:
        raise InputError("components are not available inside a traced function (use .params)") from None
    out = []
    for g, i in structure.order:
        if g == "other":
            d = host["other"][i]
            prof = structure.others[i]
            out.append(Component(prof, {k: float(d[k]) for k in PROFILE_PARAMS[prof]}, float(d["x0"]), float(d["y0"])))
        else:
            d = host[g]
            out.append(Component("dpie", {k: float(d[k][i]) for k in _DPIE_KEYS[2:]}, float(d["x0"][i]),
                                 float(d["y0"][i])))
    return tuple(out)


# =============================================================================================
# evaluation
# =============================================================================================
def _blocks(v, n_blocks: int, block: int, fill: float):
    """(n,) -> (n_blocks, block, 1), padded with ``fill``."""
    pad = n_blocks * block - v.shape[0]
    return jnp.pad(v, (0, pad), constant_values=fill).reshape(n_blocks, block, 1)


def _prepare(params, comp_block: int):
    """Per-call constants: dPIE stacks as (n_blocks, block, 1) arrays with their trigonometry done once.

    Padding components have b0 = 0 (and harmless a = 1, s = 2, eps = 0.5), so they add exactly 0.
    """
    ell = params["dpie"]
    cir = params["dpie_circ"]
    pre_ell = pre_cir = None
    n = ell["x0"].shape[0]
    if n:
        nb = -(-n // comp_block)
        blk = min(comp_block, n)
        b = {k: _blocks(ell[k], nb, blk, f) for k, f in
             (("x0", 0.0), ("y0", 0.0), ("b0_arcsec", 0.0), ("eps", 0.5), ("phi_rad", 0.0), ("a_arcsec", 1.0),
              ("s_arcsec", 2.0))}
        pre_ell = P.dpie_prepare(b["x0"], b["y0"], b["b0_arcsec"], b["eps"], b["phi_rad"], b["a_arcsec"],
                                 b["s_arcsec"])
    n = cir["x0"].shape[0]
    if n:
        nb = -(-n // comp_block)
        blk = min(comp_block, n)
        pre_cir = {k: _blocks(cir[k], nb, blk, f) for k, f in
                   (("x0", 0.0), ("y0", 0.0), ("b0_arcsec", 0.0), ("a_arcsec", 1.0), ("s_arcsec", 2.0))}
    return pre_ell, pre_cir


def _sum_blocks(kernel, pre, x, y):
    """Sum over components of kernel(x, y, block) with blocks of components on the leading axis of ``pre``.

    One block: a single broadcast (block, n_pts) evaluation; several: ``lax.scan`` over blocks, so
    temporaries stay at block x n_pts (cache-sized on CPU, large enough to fill a GPU).
    """
    xr = x[None, :]
    yr = y[None, :]
    n_blocks = jax.tree_util.tree_leaves(pre)[0].shape[0]
    if n_blocks == 1:
        bx, by = kernel(xr, yr, jax.tree_util.tree_map(lambda v: v[0], pre))
        return jnp.sum(bx, axis=0), jnp.sum(by, axis=0)

    def body(carry, blk):
        bx, by = kernel(xr, yr, blk)
        return (carry[0] + jnp.sum(bx, axis=0), carry[1] + jnp.sum(by, axis=0)), None

    (ax, ay), _ = jax.lax.scan(body, (jnp.zeros_like(x), jnp.zeros_like(y)), pre)
    return ax, ay


def _circ_kernel(x, y, c):
    return P.dpie_deflection_circular(x, y, c["x0"], c["y0"], c["b0_arcsec"], c["a_arcsec"], c["s_arcsec"])


def _eval_chunk(pre_ell, pre_cir, others, params, x, y):
    """Total deflection at 1-D points x, y (arcsec)."""
    ax = jnp.zeros_like(x)
    ay = jnp.zeros_like(y)
    if pre_ell is not None:
        bx, by = _sum_blocks(P.dpie_deflection_prepared, pre_ell, x, y)
        ax = ax + bx
        ay = ay + by
    if pre_cir is not None:
        bx, by = _sum_blocks(_circ_kernel, pre_cir, x, y)
        ax = ax + bx
        ay = ay + by
    for prof, d in zip(others, params["other"]):
        args = (d["x0"], d["y0"]) + tuple(d[k] for k in PROFILE_PARAMS[prof])
        bx, by = _KERNELS[prof][0](x, y, *args)
        ax = ax + bx
        ay = ay + by
    return ax, ay


def _deflection_impl(params, x, y, others: tuple, chunk_size: int, comp_block: int):
    x = jnp.asarray(x, dtype=jnp.float64)
    y = jnp.asarray(y, dtype=jnp.float64)
    x, y = jnp.broadcast_arrays(x, y)
    shape = x.shape
    xf = x.reshape(-1)
    yf = y.reshape(-1)
    n = xf.shape[0]
    if n == 0:
        return jnp.zeros(shape), jnp.zeros(shape)
    pre_ell, pre_cir = _prepare(params, comp_block)
    if n <= chunk_size:
        ax, ay = _eval_chunk(pre_ell, pre_cir, others, params, xf, yf)
    else:
        n_chunks = -(-n // chunk_size)
        pad = n_chunks * chunk_size - n
        xc = jnp.pad(xf, (0, pad)).reshape(n_chunks, chunk_size)
        yc = jnp.pad(yf, (0, pad)).reshape(n_chunks, chunk_size)
        ax, ay = jax.lax.map(lambda xy: _eval_chunk(pre_ell, pre_cir, others, params, xy[0], xy[1]), (xc, yc))
        ax = ax.reshape(-1)[:n]
        ay = ay.reshape(-1)[:n]
    return ax.reshape(shape), ay.reshape(shape)


# static: the profile names of the non-dPIE components (the dPIE groups are fixed by array shapes)
_deflection_jit = jax.jit(_deflection_impl, static_argnames=("others", "chunk_size", "comp_block"))


def parametric_deflection(params, x_arcsec, y_arcsec, *, structure: LensStructure, chunk_size: int = DEFAULT_CHUNK,
                          comp_block: int = DEFAULT_COMP_BLOCK):
    """Deflection (arcsec, D_LS/D_S = 1, components East/North) of a parametric lens given as (params, structure).

    Pure and jitted (one compilation per structure, point-array shape and chunk size); ``params`` may
    be traced, so it composes with ``jax.vmap`` over stacked realisations and with ``jax.grad``.
    Points are evaluated in chunks of ``chunk_size`` (``jax.lax.map``); within a chunk the dPIE
    components are summed in blocks of ``comp_block`` as (comp_block, chunk) arrays (``lax.scan``
    over blocks), so memory stays at comp_block x chunk x 8 B per temporary.
    """
    return _deflection_jit(params, x_arcsec, y_arcsec, others=tuple(structure.others), chunk_size=int(chunk_size),
                           comp_block=int(comp_block))


class _LensAux:
    """Static pytree data of a ParametricLens; ``meta`` rides along but takes no part in equality."""

    __slots__ = ("name", "frame", "z_lens", "structure", "footprint", "chunk_size", "comp_block", "meta")

    def __init__(self, name, frame, z_lens, structure, footprint, chunk_size, comp_block, meta):
        self.name, self.frame, self.z_lens = name, frame, z_lens
        self.structure, self.footprint, self.chunk_size, self.meta = structure, footprint, chunk_size, meta
        self.comp_block = comp_block

    def _key(self):
        return (self.name, self.frame, self.z_lens, self.structure, self.footprint, self.chunk_size, self.comp_block)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, _LensAux) and self._key() == other._key()


class ParametricLens:
    """A lens made of analytic components (:class:`Component`), a :class:`~hilens_infer.lens.base.LensModel`.

    Parameters
    ----------
    name: label of the model.
    frame: the :class:`~hilens_infer.sky.SkyFrame` of the component offsets (x East, y North, arcsec).
    z_lens: lens redshift.
    components: the components (non-empty).
    footprint: (xmin, xmax, ymin, ymax) arcsec where the model is defined, or None (everywhere).
    meta: free-form metadata (e.g. the spec or .par file it came from).
    chunk_size: points per chunk of the evaluation (``jax.lax.map`` over chunks).
    comp_block: dPIE components evaluated together (memory ~ comp_block x chunk_size x 8 B per temporary).
    """

    def __init__(self, name: str, frame: SkyFrame, z_lens: float, components: Sequence[Component],
                 footprint=None, meta: dict | None = None, chunk_size: int = DEFAULT_CHUNK,
                 comp_block: int = DEFAULT_COMP_BLOCK):
        if not isinstance(frame, SkyFrame):
            raise InputError(f"frame must be a SkyFrame, got {type(frame).__name__}")
        components = tuple(components)
        if not components:
            raise InputError("a ParametricLens needs at least one component")
        for i, c in enumerate(components):
            if not isinstance(c, Component):
                raise InputError(f"component {i + 1} must be a Component, got {type(c).__name__}")
        self.name = str(name)
        self.frame = frame
        self.z_lens = in_range("z_lens", z_lens, 0, None)
        self._footprint = _check_footprint(footprint)
        self.meta = dict(meta or {})
        if int(chunk_size) < 1:
            raise InputError(f"chunk_size must be a positive integer, got {chunk_size!r}")
        self.chunk_size = int(chunk_size)
        if int(comp_block) < 1:
            raise InputError(f"comp_block must be a positive integer, got {comp_block!r}")
        self.comp_block = int(comp_block)
        self._structure, self._params = _pack(components)
        self._components = components

    # ---- pytree --------------------------------------------------------------------------
    def _tree_flatten(self):
        aux = _LensAux(self.name, self.frame, self.z_lens, self._structure, self._footprint, self.chunk_size,
                       self.comp_block, self.meta)
        return (self._params,), aux

    @classmethod
    def _tree_unflatten(cls, aux: _LensAux, children):
        obj = object.__new__(cls)
        obj.name, obj.frame, obj.z_lens = aux.name, aux.frame, aux.z_lens
        obj._structure, obj._footprint, obj.chunk_size = aux.structure, aux.footprint, aux.chunk_size
        obj.comp_block = aux.comp_block
        obj.meta = aux.meta
        obj._params = children[0]
        obj._components = None
        return obj

    # ---- parameters ----------------------------------------------------------------------
    @property
    def params(self):
        """The numbers of the model as a pytree: {"dpie": {...arrays}, "dpie_circ": {...}, "other": (dict, ...)}."""
        return self._params

    @property
    def structure(self) -> LensStructure:
        """The static structure (hashable): same structure -> same compiled deflection."""
        return self._structure

    @property
    def components(self) -> tuple[Component, ...]:
        """The components, in the order given (rebuilt from :attr:`params` for lenses made by :meth:`with_params`)."""
        if self._components is None:
            self._components = _unpack(self._structure, self._params)
        return self._components

    def with_params(self, params) -> "ParametricLens":
        """A lens of the same structure with other numbers (same tree and array shapes as :attr:`params`).

        No recompilation: the new lens reuses the compiled :func:`parametric_deflection`. ``params``
        may contain tracers (inside jit/vmap). The elliptical/circular dPIE grouping is kept as is
        (an elliptical-group component with eps below 2e-4 is still evaluated with the elliptical
        formula, which differs from Lenstool's circular switch by O(eps)); use
        :meth:`replace_components` to regroup.
        """
        if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(self._params):
            raise InputError("with_params: the parameter tree differs from this lens's (use replace_components)")
        for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(self._params)):
            if jnp.shape(a) != jnp.shape(b):
                raise InputError(f"with_params: array shape {jnp.shape(a)} differs from {jnp.shape(b)}")
        params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.float64), params)
        _, aux = self._tree_flatten()
        return ParametricLens._tree_unflatten(aux, (params,))

    def replace_components(self, components: Sequence[Component]) -> "ParametricLens":
        """A new lens with the same name, frame, redshift, footprint and meta but other components."""
        return ParametricLens(self.name, self.frame, self.z_lens, components, self._footprint, self.meta,
                              self.chunk_size, self.comp_block)

    # ---- LensModel -----------------------------------------------------------------------
    def deflection_arcsec(self, x_arcsec, y_arcsec):
        """Deflection (East, North) in arcsec for D_LS/D_S = 1 at frame offsets (arcsec); jitted."""
        return parametric_deflection(self._params, x_arcsec, y_arcsec, structure=self._structure,
                                     chunk_size=self.chunk_size, comp_block=self.comp_block)

    def linear_efficiency(self, z_source: float, cosmology: Cosmology | None = None) -> float:
        """D_LS/D_S: source_positions is exactly theta - eff * deflection (single plane; see lens.base)."""
        return single_plane_efficiency(self, z_source, cosmology)

    def source_positions(self, x_arcsec, y_arcsec, z_source: float, cosmology: Cosmology | None = None):
        """Source-plane positions (arcsec, frame offsets): beta = theta - (D_LS/D_S) alpha (single plane)."""
        return ray_shoot_single_plane(self, x_arcsec, y_arcsec, z_source, cosmology)

    def footprint(self):
        """(xmin, xmax, ymin, ymax) arcsec where the model is defined, or None (analytic: everywhere)."""
        return self._footprint

    # ---- extras --------------------------------------------------------------------------
    def convergence(self, x_arcsec, y_arcsec):
        """Closed-form convergence summed over components (D_LS/D_S = 1; point masses contribute 0 off-centre)."""
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        return sum(c.convergence(x, y) for c in self.components)

    def potential_arcsec2(self, x_arcsec, y_arcsec):
        """Lens potential (arcsec^2, D_LS/D_S = 1) summed over components."""
        x = jnp.asarray(x_arcsec, dtype=jnp.float64)
        y = jnp.asarray(y_arcsec, dtype=jnp.float64)
        return sum(c.potential_arcsec2(x, y) for c in self.components)

    def fingerprint(self) -> dict:
        """Canonical description of the lens's numbers (for cache keys; see ``lens/cache.py``).

        Frame (RA/Dec, deg), z_lens, footprint and each component (profile, kernel parameters,
        centre; in order). Name, meta and the evaluation chunking (which do not change the
        deflection) are left out. Needs concrete parameters (not inside a traced function).
        """
        comps = [[c.profile, [[k, float(v)] for k, v in c.params.items()], float(c.x0_arcsec), float(c.y0_arcsec)]
                 for c in self.components]
        return {"type": "ParametricLens", "frame": [float(self.frame.ra0_deg), float(self.frame.dec0_deg)],
                "z_lens": float(self.z_lens),
                "footprint": None if self._footprint is None else [float(v) for v in self._footprint],
                "components": comps}

    def describe(self) -> dict:
        """A plain-dict summary (for metadata and logs)."""
        counts: dict[str, int] = {}
        for g, i in self._structure.order:
            prof = "dpie" if g != "other" else self._structure.others[i]
            counts[prof] = counts.get(prof, 0) + 1
        return {"name": self.name, "kind": "parametric", "z_lens": self.z_lens,
                "frame": {"ra0_deg": self.frame.ra0_deg, "dec0_deg": self.frame.dec0_deg},
                "n_components": len(self._structure.order), "profiles": counts,
                "footprint": None if self._footprint is None else list(self._footprint),
                **({"spec": self.meta["spec"]} if "spec" in self.meta else {})}

    def __repr__(self):
        return (f"ParametricLens(name={self.name!r}, z_lens={self.z_lens}, "
                f"frame=({self.frame.ra0_deg}, {self.frame.dec0_deg}), n_components={len(self._structure.order)})")


jax.tree_util.register_pytree_node(ParametricLens, ParametricLens._tree_flatten, ParametricLens._tree_unflatten)


def _check_footprint(fp):
    if fp is None:
        return None
    try:
        vals = tuple(float(v) for v in fp)
    except (TypeError, ValueError):
        raise InputError(f"footprint must be (xmin, xmax, ymin, ymax) in arcsec or None, got {fp!r}") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or not (vals[0] < vals[1] and vals[2] < vals[3]):
        raise InputError(f"footprint must be finite (xmin, xmax, ymin, ymax) with xmin < xmax, ymin < ymax, got {fp!r}")
    return vals


# =============================================================================================
# analytic specs (CLI)
# =============================================================================================
@dataclass(frozen=True)
class _Key:
    description: str
    default: float | None = None      # None: required


_COMMON_KEYS = {
    "ra": "right ascension of the centre, deg",
    "dec": "declination of the centre, deg",
    "z": "lens redshift",
}

SPEC_KEYS: dict[str, dict[str, _Key]] = {
    "point": {"theta_e": _Key("Einstein radius, arcsec (D_LS/D_S = 1)")},
    "sis": {"theta_e": _Key("Einstein radius, arcsec (D_LS/D_S = 1)")},
    "sie": {"theta_e": _Key("Einstein radius, arcsec (D_LS/D_S = 1)"), "q": _Key("axis ratio b/a in (0, 1]", 1.0),
            "pa": _Key("major-axis position angle, deg East of North", 0.0), "core": _Key("core radius, arcsec", 0.0)},
    "nfw": {"kappa_s": _Key("convergence scale rho_s r_s / Sigma_cr (D_LS/D_S = 1)"),
            "r_s": _Key("scale radius, arcsec")},
    "shear": {"gamma": _Key("shear amplitude (D_LS/D_S = 1)"),
              "pa": _Key("direction of image stretching, deg East of North", 0.0)},
    "sheet": {"kappa": _Key("convergence of the sheet (D_LS/D_S = 1)")},
    "dpie": {"v_disp": _Key("velocity dispersion, km/s (Lenstool v_disp)"),
             "e": _Key("Lenstool mass ellipticity (a^2-b^2)/(a^2+b^2) in [0, 1)", 0.0),
             "pa": _Key("major-axis position angle, deg East of North", 0.0),
             "core": _Key("core radius, arcsec"), "cut": _Key("cut radius, arcsec (> core)")},
}

# a '+' separates components when followed by a name and ':' (or by another '+' or the end, which
# makes an empty component and an error); '+' inside numbers ("1e+3", "dec=+2.5") is left alone
_SPLIT = re.compile(r"\+(?=\s*(?:[A-Za-z_][A-Za-z0-9_]*\s*(?::|\+|$)|\+|$))")


def _phi_from_pa(pa_deg: float) -> float:
    """Kernel angle (rad, ccw from +x = East towards +y = North) of a sky PA (deg East of North): pi/2 - PA."""
    return math.pi / 2.0 - math.radians(pa_deg)


def _pa_from_phi(phi_rad: float) -> float:
    return float(np.mod(90.0 - math.degrees(phi_rad), 360.0))


def _parse_component(i: int, text: str):
    """-> (profile, values dict of floats in user units, label)."""
    head, sep, body = text.partition(":")
    prof = head.strip().lower()
    label = f"lens spec component {i} ({text.strip()!r})"
    if not prof:
        raise InputError(f"{label}: expected '<profile>:key=value,...' with profile one of "
                         f"{', '.join(sorted(SPEC_KEYS))}")
    if prof not in SPEC_KEYS:
        raise InputError(f"{label}: unknown profile {head.strip()!r}; known profiles: {', '.join(sorted(SPEC_KEYS))}")
    keys = SPEC_KEYS[prof]
    allowed = list(keys) + list(_COMMON_KEYS)
    label = f"lens spec component {i} ({prof})"
    values: dict[str, float] = {}
    for item in (body.split(",") if body.strip() else []):
        if not item.strip():
            raise InputError(f"{label}: empty item in {text.strip()!r} (stray comma?)")
        k, eq, v = item.partition("=")
        k = k.strip().lower()
        if not eq:
            raise InputError(f"{label}: expected key=value, got {item.strip()!r}")
        if k not in allowed:
            raise InputError(f"{label}: unknown key {k!r} for profile {prof!r}; expected one of: {', '.join(allowed)}")
        if k in values:
            raise InputError(f"{label}: key {k!r} given twice")
        try:
            val = float(v.strip())
        except ValueError:
            raise InputError(f"{label}: {k} must be a number ({keys[k].description if k in keys else _COMMON_KEYS[k]}), "
                             f"got {v.strip()!r}") from None
        if not math.isfinite(val):
            raise InputError(f"{label}: {k} must be finite, got {v.strip()!r}")
        values[k] = val
    for k, spec in keys.items():
        if k not in values:
            if spec.default is None:
                raise InputError(f"{label}: missing required key {k!r} ({spec.description})")
            values[k] = spec.default
    if ("ra" in values) != ("dec" in values):
        raise InputError(f"{label}: give both ra and dec (deg) or neither")
    return prof, values, label


def _kernel_params(prof: str, v: dict, label: str) -> dict:
    """User units -> kernel units, with range checks that name the user's key."""
    def chk(key, lo=None, hi=None, lo_open=False, hi_open=False, unit=""):
        return in_range(f"{label}: {key}", v[key], lo, hi, lo_open=lo_open, hi_open=hi_open, unit=unit)

    if prof in ("point", "sis"):
        return {"theta_e": chk("theta_e", 0, None, unit="arcsec")}
    if prof == "sie":
        return {"theta_e": chk("theta_e", 0, None, unit="arcsec"), "q": chk("q", 0, 1, lo_open=True),
                "phi_rad": _phi_from_pa(v["pa"]), "s_arcsec": chk("core", 0, None, unit="arcsec")}
    if prof == "nfw":
        return {"kappa_s": chk("kappa_s", 0, None), "r_s_arcsec": chk("r_s", 0, None, lo_open=True, unit="arcsec")}
    if prof == "shear":
        g = chk("gamma", 0, None)
        phi = _phi_from_pa(v["pa"])
        return {"gamma1": g * math.cos(2 * phi), "gamma2": g * math.sin(2 * phi)}
    if prof == "sheet":
        return {"kappa": v["kappa"]}
    if prof == "dpie":
        sig = chk("v_disp", 0, None, unit="km/s")
        e = chk("e", 0, 1, hi_open=True)
        core = chk("core", 0, None, unit="arcsec")
        cut = chk("cut", 0, None, lo_open=True, unit="arcsec")
        if not cut > core:
            raise InputError(f"{label}: cut must be larger than core, got cut={cut!r}, core={core!r} arcsec")
        return {"b0_arcsec": float(P.dpie_b0_arcsec(sig)), "eps": float(P.dpie_eps_from_lenstool(e)),
                "phi_rad": _phi_from_pa(v["pa"]), "a_arcsec": core, "s_arcsec": cut}
    raise AssertionError(prof)  # pragma: no cover


def parse_lens_spec(spec: str, z_lens: float | None = None, frame: SkyFrame | None = None,
                    name: str | None = None) -> ParametricLens:
    """Build a :class:`ParametricLens` from a CLI spec such as ``sis:theta_e=30,ra=39.97,dec=-1.58``.

    Components are joined with ``+``; each is ``<profile>:key=value,...`` with profiles and keys

    * ``point:theta_e`` / ``sis:theta_e`` (arcsec)
    * ``sie:theta_e,q=1,pa=0,core=0`` (arcsec, axis ratio, deg East of North, arcsec)
    * ``nfw:kappa_s,r_s`` (dimensionless, arcsec)
    * ``shear:gamma,pa=0`` (pa: direction along which images are stretched, deg East of North)
    * ``sheet:kappa``
    * ``dpie:v_disp,e=0,pa=0,core,cut`` (km/s, Lenstool mass ellipticity, deg, arcsec, arcsec)

    and on any component ``ra``, ``dec`` (deg) and ``z`` (lens redshift; all given values must
    agree, and agree with ``z_lens`` if passed). Strengths are for D_LS/D_S = 1. Position angles
    become kernel angles phi = pi/2 - PA in the internal frame (x East, y North). The frame is
    centred on the first component's ra/dec (or ``frame`` if given); a component without ra/dec sits
    at the frame centre; with no ra/dec anywhere and no ``frame`` the frame is (0, 0) deg.
    Errors (:class:`~hilens_infer.errors.InputError`) name the component, the key and what was expected.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise InputError("lens spec is empty: expected e.g. 'sis:theta_e=30,ra=39.97,dec=-1.58'")
    text = spec.strip()
    parts = _SPLIT.split(text)
    parsed = []
    for i, part in enumerate(parts, start=1):
        if not part.strip():
            raise InputError(f"lens spec {text!r}: component {i} is empty (stray '+'?)")
        parsed.append(_parse_component(i, part))

    # lens redshift
    z = None
    z_from = None
    if z_lens is not None:
        z = in_range("z_lens", z_lens, 0, None, lo_open=True)
        z_from = "z_lens"
    for prof, v, label in parsed:
        if "z" in v:
            zi = in_range(f"{label}: z", v["z"], 0, None, lo_open=True)
            if z is not None and abs(zi - z) > 1e-9:
                raise InputError(f"{label}: z={zi:g} disagrees with {z_from}={z:g} (one lens redshift per spec)")
            if z is None:
                z, z_from = zi, f"{label} z"
    if z is None:
        raise InputError(f"lens spec {text!r}: no lens redshift; add z=<z_lens> to a component or pass z_lens")

    # frame and positions
    if frame is None:
        first = parsed[0][1]
        if "ra" in first:
            frame = SkyFrame(in_range(f"{parsed[0][2]}: ra", first["ra"], -360, 360, unit="deg"),
                             in_range(f"{parsed[0][2]}: dec", first["dec"], -90, 90, unit="deg"))
        elif any("ra" in v for _, v, _ in parsed):
            raise InputError(f"{parsed[0][2]}: give ra and dec on the first component (it defines the lens frame) "
                             "or none at all")
        else:
            frame = SkyFrame(0.0, 0.0)
    elif not isinstance(frame, SkyFrame):
        raise InputError(f"frame must be a SkyFrame, got {type(frame).__name__}")

    comps = []
    for prof, v, label in parsed:
        x0 = y0 = 0.0
        if "ra" in v:
            ra = in_range(f"{label}: ra", v["ra"], -360, 360, unit="deg")
            dec = in_range(f"{label}: dec", v["dec"], -90, 90, unit="deg")
            try:
                x0, y0 = (float(t) for t in frame.to_offsets(ra, dec))
            except ValueError as exc:
                raise InputError(f"{label}: ra/dec ({ra}, {dec}) cannot be projected in the lens frame: {exc}") from None
        comps.append(Component(prof, _kernel_params(prof, v, label), x0, y0))
    return ParametricLens(name or text, frame, z, comps, meta={"spec": text, "source": "analytic spec"})


def format_lens_spec(lens: ParametricLens) -> str:
    """The analytic spec (user units) of a :class:`ParametricLens`; ``parse_lens_spec`` reads it back.

    Every component gets ra/dec (from the lens frame) and the first one carries ``z``; floats are
    written with ``repr`` so that the round trip is exact up to the sky projection (~1e-9 arcsec).
    """
    out = []
    for i, c in enumerate(lens.components):
        p = c.params
        if c.profile in ("point", "sis"):
            items = {"theta_e": p["theta_e"]}
        elif c.profile == "sie":
            items = {"theta_e": p["theta_e"], "q": p["q"], "pa": _pa_from_phi(p["phi_rad"]), "core": p["s_arcsec"]}
        elif c.profile == "nfw":
            items = {"kappa_s": p["kappa_s"], "r_s": p["r_s_arcsec"]}
        elif c.profile == "shear":
            g = math.hypot(p["gamma1"], p["gamma2"])
            items = {"gamma": g, "pa": _pa_from_phi(0.5 * math.atan2(p["gamma2"], p["gamma1"]))}
        elif c.profile == "sheet":
            items = {"kappa": p["kappa"]}
        else:
            items = {"v_disp": float(P.dpie_v_disp_kms(p["b0_arcsec"])), "e": float(P.dpie_lenstool_from_eps(p["eps"])),
                     "pa": _pa_from_phi(p["phi_rad"]), "core": p["a_arcsec"], "cut": p["s_arcsec"]}
        if c.x0_arcsec == 0.0 and c.y0_arcsec == 0.0:
            ra, dec = lens.frame.ra0_deg, lens.frame.dec0_deg
        else:
            ra, dec = (float(t) for t in lens.frame.to_radec(c.x0_arcsec, c.y0_arcsec))
        items["ra"] = ra
        items["dec"] = dec
        if i == 0:
            items["z"] = lens.z_lens
        out.append(f"{c.profile}:" + ",".join(f"{k}={float(v)!r}" for k, v in items.items()))
    return "+".join(out)
