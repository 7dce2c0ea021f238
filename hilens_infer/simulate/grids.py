"""Source-plane grids and the magnifications of many draws (:func:`magnify_draws`, :func:`source_q_min`).

The ray-traced grid (:func:`~hilens_infer.raytrace.build_source_plane_grid`) must contain
the largest disk drawn and resolve the smallest (``GridSettings.for_disk``). Each draw is put on the
coarsest pixel level that resolves it (``GridSettings.pixel_levels``: level k has pixel ``pixel_arcsec / 2^k``;
thin, nearly edge-on disks need finer levels), and each level has one grid, sized for the largest disk
the configuration can put there: the prior's mass range with R_c within +-6 sigma and axis ratios down
to :func:`source_q_min`. Which grids exist depends on the configuration only (the prior's mass range,
redshift, orientation prior, settings), never on the draws, so results do not depend on chunking
history or caches. A draw larger than its level's grid allows (R_c beyond 6 sigma, p ~ 2e-9, or an
inclination beyond 4 sigma of a fixed orientation) is traced on an extra grid made for it. The levels
of one source share one traced search lattice. A grid's rays become one flat table sorted by
source-plane distance (:class:`~hilens_infer.raytrace.RayTable`): each draw sums only the rays within
its own tail radius (:func:`~hilens_infer.raytrace.hi_disk_radius_arcsec`, < ``tail_fraction`` of its
mass outside), with exactly the weights of :meth:`~hilens_infer.raytrace.SourcePlaneGrid.magnification`,
one draw at a time in a jitted ``lax.map`` (on CPUs ~3.5x faster than vmapping the (draws, rays) block),
in float32 with float64 block sums (|d mu| / mu ~ 1e-8, half the cost of float64). The image search
box of a grid is centred on the source with half-size radius + max|alpha| (every image of a point at
beta lies |alpha(theta)| from it).

Slow lens models (Lenstool, several planes) are traced through their cached deflection table over the
image region of the configuration's largest disk (:mod:`hilens_infer.lens.tabulated`, the ``tabulation``
argument; :func:`_tabulated` is the one hook).

Holds the per-process caches ``_GRID_CACHE`` (built grids, LRU of ``_GRID_CACHE_SIZE``) and
``_ALPHA_CACHE`` (max|alpha| per lens, z, box).
"""
from __future__ import annotations

import atexit
import dataclasses
import functools
import math
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..cosmology import Cosmology, default_cosmology
from ..errors import InputError
from ..lens.base import model_footprint
from ..settings import grid_threads
from ..hi.disk import Q_MIN, solve_rd_kpc_numpy
from ..jaxcache import compile_stats
from ..lens.tabulated import LensTabulation, should_tabulate, table_digest, tabulated_for_source
from ..raytrace import GridSettings, build_source_plane_grid, hi_disk_params, hi_disk_radius_arcsec, warm_up
from ..raytrace.tracer import TRACE_CHUNK, Tracer, chunked, shooter
from ..sources import Source
from . import gridstore
from .priors import NuisancePriors

#: sigma range of ln R_c a level's grid is sized for (draws beyond get their own grid)
_RC_NSIGMA = 6.0
#: sigma range of a fixed orientation's inclination scatter the level grids are sized for
_INC_NSIGMA = 4.0
#: grids kept per process (LRU), keyed by lens, redshift, centre, radius and settings (a task uses 3-6)
_GRID_CACHE_SIZE = 8


_GRID_CACHE: "OrderedDict[tuple, object]" = OrderedDict()


@functools.lru_cache(maxsize=4096)
def rd_range_kpc(lo: float, hi: float, ln_rc_lo: float, ln_rc_hi: float) -> tuple[float, float]:
    """Min and max r_d [kpc] over log M_HI in [lo, hi] and ln R_c in [ln_rc_lo, ln_rc_hi] (dense 17 x 17 sample)."""
    m = np.linspace(lo, hi, 17)
    lr = np.linspace(ln_rc_lo, ln_rc_hi, 17)
    M, L = np.meshgrid(m, lr)
    rd = solve_rd_kpc_numpy(M.ravel(), np.exp(L.ravel()))  # NumPy: nothing to compile before the grids
    rd = rd[np.isfinite(rd)]
    if rd.size == 0:
        raise InputError(f"no Obreschkow disk solution for log M_HI in [{lo}, {hi}]")
    return float(rd.min()), float(rd.max())


def ln_rc_bounds(nuisance: NuisancePriors, rc_range=None) -> tuple[float, float]:
    """ln R_c bounds the level grids are sized for: ``rc_range`` (R_c lo, hi; equal bounds fix R_c exactly), else
    the prior's mean +- 6 sigma."""
    if rc_range is None:
        m, d = nuisance.ln_rc_mean, _RC_NSIGMA * nuisance.ln_rc_sd
        return m - d, m + d
    lo, hi = (float(v) for v in rc_range)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise InputError(f"rc_range must be (lo, hi) with 0 < lo <= hi, got {rc_range!r}")
    return math.log(lo), math.log(hi)


_ALPHA_CACHE: "OrderedDict[tuple, float]" = OrderedDict()


def _alpha_max(lens, z, centre, reach, cosmo) -> float:
    """Largest |theta - beta| [arcsec] on a 4" lattice within ``reach`` of ``centre`` (cached per lens, z, box)."""
    key = (id(lens), float(z), round(float(centre[0]), 3), round(float(centre[1]), 3), round(float(reach), 3))
    hit = _ALPHA_CACHE.get(key)
    if hit is not None and hit[0] is lens:
        return hit[1]
    g = np.arange(-reach, reach + 1e-9, 4.0)
    X, Y = np.meshgrid(centre[0] + g, centre[1] + g)
    x, y = X.ravel(), Y.ravel()
    bx, by = shooter(lens, float(z), cosmo)(x, y, finite=False)
    a = np.hypot(x - bx, y - by)
    a = float(np.max(a[np.isfinite(a)])) if np.any(np.isfinite(a)) else 0.0
    _ALPHA_CACHE[key] = (lens, a)
    while len(_ALPHA_CACHE) > 64:
        _ALPHA_CACHE.popitem(last=False)
    return a


def search_settings(st: GridSettings, centre, radius: float, lens=None, z=None, cosmo=None) -> GridSettings:
    """Settings whose search box surely holds every image of a disk of ``radius`` at ``centre`` (arcsec).

    Every image theta of a source point beta satisfies |theta - beta| = |alpha(theta)|, so the images of
    the disk lie within radius + max|alpha| of its centre: the box is centred on the source with that
    half-size (max|alpha| sampled around it, +10 % + 10", rounded up to 50"), and its centre is rounded to
    the coarse cell, so that the grids of one source share one traced search lattice; without a lens,
    the configured box is enlarged to reach |centre| + 2 radius + 20".
    """
    if lens is not None:
        fp = model_footprint(lens)
        reach = radius + 150.0
        if fp is not None:  # stay inside a map's footprint when sampling the deflection
            reach = min(reach, max(10.0, min(abs(centre[0] - fp[0]), abs(fp[1] - centre[0]),
                                             abs(centre[1] - fp[2]), abs(fp[3] - centre[1])) - 1.0))
        a = _alpha_max(lens, z, (round(float(centre[0]), 3), round(float(centre[1]), 3)), 50.0 * math.ceil(reach / 50.0),
                       cosmo)
        half = float(math.ceil((radius + 1.1 * a + 10.0 + st.coarse_pixel_arcsec) / 50.0) * 50.0)
        c = st.coarse_pixel_arcsec
        return dataclasses.replace(st, search_centre_arcsec=(round(float(centre[0]) / c) * c,
                                                             round(float(centre[1]) / c) * c),
                                   search_half_size_arcsec=half)
    need = max(abs(centre[0] - st.search_centre_arcsec[0]), abs(centre[1] - st.search_centre_arcsec[1])) \
        + 2.0 * radius + 20.0
    if need > st.search_half_size_arcsec:
        st = dataclasses.replace(st, search_half_size_arcsec=float(math.ceil(need / 10.0) * 10.0))
    return st


@dataclass(frozen=True)
class _GridSummary:
    """What is kept of a built grid besides its ray table (the grid's own arrays are dropped to save memory)."""

    pixel_arcsec: float
    radius_arcsec: float
    n_pixels: int
    n_rays: int
    settings: GridSettings


def level_grid(lens, z, centre, radius, st, cosmo, cache_key, timings, grid_cache=None):
    """(grid summary, ray table) of the images of the circle (centre, ``radius``) [arcsec] traced with the
    settings ``st`` (pixel already chosen; search box sized here), cached when ``cache_key`` is given (in
    ``grid_cache``, a dict the caller owns, else the per-process LRU ``_GRID_CACHE``). The table keeps float32
    rays only (the grid's float64 arrays are dropped: 36 bytes per ray)."""
    cache = _GRID_CACHE if grid_cache is None else grid_cache
    ts, cs = time.perf_counter(), time.process_time()
    st = search_settings(st, centre, radius, lens, z, cosmo)
    if timings is not None:  # sizing the search box (deflection sampled once per lens, z, box) counts as grid time
        timings["grid_s"] = timings.get("grid_s", 0.0) + time.perf_counter() - ts
        timings["grid_cpu_s"] = timings.get("grid_cpu_s", 0.0) + time.process_time() - cs
    key = None
    if cache_key is not None:
        key = (cache_key, float(z), round(float(centre[0]), 9), round(float(centre[1]), 9), round(radius, 9), st,
               cosmo.name)
        hit = cache.get(key)
        if hit is not None:
            if cache is _GRID_CACHE:
                _GRID_CACHE.move_to_end(key)
            return hit
    t0, c0, k0 = time.perf_counter(), time.process_time(), compile_stats()["compile_s"]
    stored = gridstore.store_key(lens, z, centre, radius, st, cosmo) if key is not None else None
    hit = None
    if stored is not None:  # traced by an earlier process: read back (the same rays and weights, float32)
        got = gridstore.load(*stored)
        if got is not None:
            sm, table = got
            hit = (_GridSummary(sm["pixel_arcsec"], sm["radius_arcsec"], sm["n_pixels"], sm["n_rays"],
                                dataclasses.replace(st, search_half_size_arcsec=sm["search_half_size_arcsec"])),
                   table)
            if timings is not None:
                timings["n_grids_read"] = timings.get("n_grids_read", 0) + 1
    if hit is None:
        try:
            g = build_source_plane_grid(lens, z, centre, radius, st, cosmo)
        except InputError as exc:
            if "edge of the search box" not in str(exc):
                raise
            st = dataclasses.replace(st, search_half_size_arcsec=2 * st.search_half_size_arcsec)
            g = build_source_plane_grid(lens, z, centre, radius, st, cosmo)
        hit = (_GridSummary(g.pixel_arcsec, g.radius_arcsec, g.n_pixels, g.n_rays, g.settings),
               g.to_ray_table(keep_float64=False))
        del g
        if stored is not None:
            sm = hit[0]
            gridstore.save(*stored, {"pixel_arcsec": sm.pixel_arcsec, "radius_arcsec": sm.radius_arcsec,
                                     "n_pixels": sm.n_pixels, "n_rays": sm.n_rays,
                                     "search_half_size_arcsec": sm.settings.search_half_size_arcsec}, hit[1])
        if timings is not None:
            timings["n_grids"] = timings.get("n_grids", 0) + 1
    if timings is not None:
        timings["grid_compile_s"] = timings.get("grid_compile_s", 0.0) + compile_stats()["compile_s"] - k0
        timings["grid_s"] = timings.get("grid_s", 0.0) + time.perf_counter() - t0
        timings["grid_cpu_s"] = timings.get("grid_cpu_s", 0.0) + time.process_time() - c0
    if key is not None:
        cache[key] = hit
        while cache is _GRID_CACHE and len(_GRID_CACHE) > _GRID_CACHE_SIZE:
            _GRID_CACHE.popitem(last=False)
    return hit


_AHEAD: set = set()


def compile_ahead(lens, z: float, cosmology: Cosmology | None = None, tabulation: LensTabulation | None = None):
    """Start compiling, in one background thread, the lens's tracer and then the ray-table evaluator, the kernels a
    simulation behind ``lens`` at source redshift ``z`` needs (once per process; the tracer per lens and redshift,
    and not for a lens ``tabulation`` will replace by its table). Returns the thread, or None when there is nothing
    to compile.

    Why: the evaluator is needed only once the grids are traced (~1.5-2 s later), so it compiles beside the grid
    phase instead of on the critical path. Called once the calling thread's NumPy set-up is done (a tracing thread
    holding the GIL slowed that ~10x); the tracer is usually compiled already by then (the mass support traces the
    footprint lattice), and two compiles at once on two cores took as long as one after the other. XLA compiles
    outside the GIL, and a call of a kernel whose compile is in flight waits for it instead of compiling again, so
    this only moves compiles off the critical path. A failed warm-up is ignored: the real call raises its own
    error."""
    seen = (id(lens), float(z), id(cosmology), id(tabulation))
    if seen in _AHEAD:  # every chunk's plan calls this: decided once per (lens, z, cosmology, tabulation); an id
        return None  # reused by a later object only skips a warm-up (the kernel then compiles when first called)
    _AHEAD.add(seen)
    jobs = []
    try:
        tab = should_tabulate(lens, LensTabulation() if tabulation is None else tabulation)
        # made here: the cached jitted function is created on the caller's thread (one compile, not one per thread)
        tr = None if tab else Tracer(lens, z, cosmology)
    except Exception:  # noqa: BLE001 -- the simulation's own call reports it
        tr = None
    tkey = ("tracer", id(tr.fn) if tr is not None else None)
    if tr is not None and tkey not in _AHEAD:
        _AHEAD.add(tkey)
        fp = model_footprint(lens)
        x0, y0 = (0.5 * (fp[0] + fp[1]), 0.5 * (fp[2] + fp[3])) if fp is not None else (0.0, 0.0)
        jobs.append(lambda: chunked(tr.fn, np.full(TRACE_CHUNK, x0), np.full(TRACE_CHUNK, y0)))
    if "eval32" not in _AHEAD:
        _AHEAD.add("eval32")
        jobs.append(warm_up)
    if not jobs:
        return None

    def run():
        for job in jobs:
            try:
                job()
            except Exception:  # noqa: BLE001 -- see the docstring
                pass

    t = threading.Thread(target=run, name="hilens-compile-ahead", daemon=True)
    t.start()
    _AHEAD_THREADS.append(t)
    return t


_AHEAD_THREADS: list = []


@atexit.register
def _join_compile_ahead() -> None:
    """At exit, wait for a compile still running in the background (an early error can end a process mid-compile):
    a daemon thread inside XLA while the interpreter tears JAX down could crash the exit."""
    for t in _AHEAD_THREADS:
        t.join(timeout=60.0)


def _grid_workers() -> int:
    """Threads that trace the grids of one call: ``$HILENS_GRID_THREADS``, else min(2, cores) (more would mostly add
    memory: each grid being traced holds its kept rays and a batch; campaign workers, one per core, set 1)."""
    return grid_threads(min(2, os.cpu_count() or 1))


def _grid_trimmed(*args):
    """:func:`level_grid` in a worker thread, then the freed heap returned to the system: each thread allocates from its
    own malloc arena, and glibc keeps what a finished build freed there (the builds' transients added up to ~100 MB
    of resident memory that was no longer used)."""
    try:
        return level_grid(*args)
    finally:
        _malloc_trim()


def _malloc_trim() -> None:
    """glibc's malloc_trim(0) (every arena); nothing elsewhere."""
    global _LIBC
    if _LIBC is None:
        try:
            import ctypes
            import ctypes.util

            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


_LIBC = None


def _grids_for(lens, z, centre, jobs, cosmo, timings, grid_cache):
    """[(summary, RayTable)] of ``jobs`` [(settings at the level, radius arcsec, cache key or None)] through
    :func:`level_grid`; the grids are traced (or read from the store, or taken from memory) in :func:`_grid_workers`
    threads, costliest (finest pixel) first, so the threads end together. Each grid is a pure function of its
    arguments, so the results do not depend on the threads. ``timings``: ``grid_s`` and ``grid_cpu_s`` get the
    phase's wall and process CPU seconds, the counts are summed over the grids."""
    workers = min(_grid_workers(), len(jobs))
    if workers <= 1:
        return [level_grid(lens, z, centre, r, st_k, cosmo, key, timings, grid_cache) for st_k, r, key in jobs]
    from concurrent.futures import ThreadPoolExecutor

    Tracer(lens, z, cosmo)  # the lens's jitted tracer is made on this thread: one compiled kernel, not one per thread
    t0, c0 = time.perf_counter(), time.process_time()
    local = [{} for _ in jobs]
    # costliest first (finest pixel first): the longest build starts at once and the short ones fill in after
    order = sorted(range(len(jobs)), key=lambda i: jobs[i][0].pixel_arcsec)
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="hilens-grid") as ex:
        futs = {i: ex.submit(_grid_trimmed, lens, z, centre, jobs[i][1], jobs[i][0], cosmo, jobs[i][2], local[i],
                             grid_cache) for i in order}
        out = [futs[i].result() for i in range(len(jobs))]
    if timings is not None:
        for d in local:
            for k, v in d.items():
                if k not in ("grid_s", "grid_cpu_s"):
                    timings[k] = timings.get(k, 0) + v
        timings["grid_s"] = timings.get("grid_s", 0.0) + time.perf_counter() - t0
        timings["grid_cpu_s"] = timings.get("grid_cpu_s", 0.0) + time.process_time() - c0
    return out


def _level_rd_max(k: int, rd_hi: float, q_lo: float, st: GridSettings) -> float:
    """Largest r_d [arcsec] a disk at pixel level ``k`` can have when r_d <= rd_hi and q >= q_lo.

    A disk is at level k above the coarsest when the next coarser pixel p_(k-1) = 2 p_k fails a rule of
    :meth:`GridSettings.pixel_levels`: r_d < min_pixels_per_rd p_(k-1) or q r_d < min_pixels_per_thickness
    p_(k-1); the bound is largest at q_lo. The coarsest level takes every disk up to rd_hi.
    """
    if k == st.coarsest_level:
        return rd_hi
    p_prev = st.pixel_arcsec / 2.0 ** (k - 1)
    t = max(st.min_pixels_per_rd * p_prev, st.min_pixels_per_thickness * p_prev / max(q_lo, Q_MIN))
    return min(rd_hi, t)


def _tabulated(lens, z, centre, radius, st, cosmo, tabulation, timings):
    """(lens, record): the lens traced for this source -- its cached table over the image region of the
    largest disk (``radius`` arcsec) in the search box the tracer will use, where ``tabulation`` asks for
    one (:mod:`hilens_infer.lens.tabulated`), else ``(lens, None)``."""
    if not should_tabulate(lens, tabulation):
        return lens, None
    t0, c0 = time.perf_counter(), time.process_time()
    ss = search_settings(st, centre, radius, lens, z, cosmo)
    out = tabulated_for_source(lens, z, centre, radius, ss.search_centre_arcsec, ss.search_half_size_arcsec,
                               tabulation, cosmo, outer_pixel_arcsec=0.5 * st.coarse_pixel_arcsec)
    if timings is not None:  # tabulating (or reading the table from the disk cache) counts as grid time
        timings["tabulate_s"] = timings.get("tabulate_s", 0.0) + time.perf_counter() - t0
        timings["grid_s"] = timings.get("grid_s", 0.0) + time.perf_counter() - t0
        timings["grid_cpu_s"] = timings.get("grid_cpu_s", 0.0) + time.process_time() - c0
    return out


def _traced_lens(lens, z, centre, rd_hi, st, cosmo, tabulation, timings, cache_key):
    """(lens traced, table record or None, grid cache key): :func:`_tabulated` for the largest disk of the
    configuration (scale length ``rd_hi`` arcsec), the cache key set apart for a table."""
    lens, tab = _tabulated(lens, z, centre, hi_disk_radius_arcsec(rd_hi, st.tail_fraction),
                           st.at_level(st.coarsest_level), cosmo,
                           LensTabulation() if tabulation is None else tabulation, timings)
    if tab is not None and cache_key is not None:  # a traced table is not the model: grids apart
        cache_key = (cache_key, "table", table_digest(lens))
    return lens, tab, cache_key


def _plan(lens, z, centre, draws, st, cosmo, nuisance, cache_key, timings, log_mhi_range, q_min, tabulation,
          rc_range):
    """What :func:`magnify_draws` traces for ``draws``: (disk parameters, r_d [arcsec], kpc per arcsec, the lens
    traced (its table or itself), the table record, the grid cache key, the grids [(level, draw indices, r_d max
    [arcsec], "level" or "overflow")])."""
    nz = nuisance or NuisancePriors()
    p = hi_disk_params(draws["log_mhi"], draws["r_c"], draws["inc_deg"], draws["pa_deg"], centre[0], centre[1],
                       z, cosmo)
    p = {k: np.asarray(v, dtype=float) for k, v in p.items()}
    # only now, not before the mass support: the set-up above is NumPy on this thread, which a tracing thread
    # holding the GIL slows ~10x (and two compiles at once on two cores took as long as one after the other)
    compile_ahead(lens, z, cosmo, tabulation)
    rd = p["r_d_arcsec"]
    if not np.all(np.isfinite(rd)):
        bad = int(np.argmax(~np.isfinite(rd)))
        raise InputError(f"no HI disk solution for draw {bad} (log M_HI = {draws['log_mhi'][bad]:.3f}, "
                         f"R_c = {draws['r_c'][bad]:.3g})")
    kpa = float(cosmo.kpc_per_arcsec(z))
    lm = np.asarray(draws["log_mhi"], float)
    lo, hi = log_mhi_range or (float(lm.min()), float(lm.max()))
    rd_hi = rd_range_kpc(float(lo), float(hi), *ln_rc_bounds(nz, rc_range))[1] / kpa
    q_lo = Q_MIN if q_min is None else max(float(q_min), Q_MIN)
    lens, tab, cache_key = _traced_lens(lens, z, centre, rd_hi, st, cosmo, tabulation, timings, cache_key)
    level = st.pixel_levels(rd, np.abs(np.cos(p["inc_rad"])))
    plan = []
    for k in np.unique(level):
        sel = np.nonzero(level == k)[0]
        rd_max = _level_rd_max(int(k), rd_hi, q_lo, st) * (1 + 1e-9)
        plan.append((int(k), sel[rd[sel] <= rd_max], rd_max, "level"))
        over = sel[rd[sel] > rd_max]
        if over.size:  # beyond what the prior puts on this level: a grid made for exactly these draws
            plan.append((int(k), over, float(rd[over].max()), "overflow"))
    return p, rd, kpa, lens, tab, cache_key, [j for j in plan if j[1].size]


def prepare_for_draws(lens, z: float, centre, draws: dict, settings: GridSettings | None = None,
                      cosmology: Cosmology | None = None, nuisance: NuisancePriors | None = None, *, cache_key,
                      log_mhi_range=None, q_min: float | None = None, tabulation: LensTabulation | None = None,
                      rc_range=None, timings: dict | None = None) -> int:
    """Build now (in :func:`_grid_workers` threads) every level grid :func:`magnify_draws` will use for ``draws``
    with the same arguments, so that later calls on any subset of them (the chunks of an ensemble) find them in
    memory; returns the number of grids. Grids made for single draws beyond their level ("overflow") are left to
    those calls."""
    st = settings or GridSettings()
    cosmo = cosmology or default_cosmology()
    _, _, _, lens, _, cache_key, plan = _plan(lens, z, centre, draws, st, cosmo, nuisance, cache_key, timings,
                                              log_mhi_range, q_min, tabulation, rc_range)
    jobs = [(st.at_level(k), hi_disk_radius_arcsec(r_max, st.tail_fraction), cache_key)
            for k, _, r_max, what in plan if what == "level"]
    _grids_for(lens, z, centre, jobs, cosmo, timings, None)
    return len(jobs)


def magnify_draws(lens, z: float, centre, draws: dict, settings: GridSettings | None = None,
                  cosmology: Cosmology | None = None, nuisance: NuisancePriors | None = None,
                  cache_key=None, timings: dict | None = None, log_mhi_range=None,
                  q_min: float | None = None, tabulation: LensTabulation | None = None, rc_range=None,
                  grid_cache: dict | None = None) -> dict:
    """mu_HI and r_d for many draws of one source (centre: source-plane x, y arcsec in the lens frame).

    ``draws``: arrays ``log_mhi``, ``r_c``, ``inc_deg``, ``pa_deg``. Each draw is traced at the coarsest
    pixel level that resolves it (``GridSettings.pixel_levels``, the rules of ``for_disk``), on one
    grid per level. A level's grid is sized for the largest disk the prior can put on it: the r_d range
    of ``log_mhi_range`` (the prior's support; default the draws' range) with R_c within +-6 sigma, and
    axis ratios down to ``q_min`` (default hi.disk.Q_MIN, i.e. any inclination); ``rc_range`` (R_c lo, hi;
    equal values fix R_c exactly) replaces the +-6 sigma range of R_c; so which grids exist
    depends on the configuration, never on the draws, and results do not depend on chunking history or
    caches. Each draw sums only the rays within its own tail radius
    (:class:`~hilens_infer.raytrace.RayTable`); draws larger than their level's grid allows (R_c beyond
    6 sigma, or q < ``q_min``) are traced on an extra grid made for them. ``tabulation`` (default
    ``LensTabulation()``, mode "auto"): slow models (Lenstool, several planes, many components) are traced
    through their cached deflection table over the image region of the largest disk of the configuration
    (:mod:`hilens_infer.lens.tabulated`; rays outside it are traced directly); ``LensTabulation("direct")``
    traces the model itself. ``grid_cache``: a dict of the caller's holding the level grids
    (:class:`~hilens_infer.simulate.Magnifier`), instead of the per-process LRU. ``timings`` (a dict, added to):
    ``grid_s``, ``grid_compile_s`` (compilation inside grid building), ``mu_s``, ``n_grids``, ``n_draws``,
    ``compile_s`` and ``n_compiles`` (whole call). Returns ``{"mu", "r_d_kpc", "grids", "tabulation"}``
    (``grids``: one dict per grid used: level, pixel, radius, rays, draws; ``tabulation``: the table's record
    or None). Raises if any
    magnification is not finite and > 0.
    """
    st = settings or GridSettings()
    cosmo = cosmology or default_cosmology()
    p, rd, kpa, lens, tab, cache_key, plan = _plan(lens, z, centre, draws, st, cosmo, nuisance, cache_key, timings,
                                                   log_mhi_range, q_min, tabulation, rc_range)
    n = rd.size
    mu = np.full(n, np.nan)
    info = []
    t0, c0 = time.perf_counter(), time.process_time()
    k_before = compile_stats()
    g_before = (timings or {}).get("grid_s", 0.0)
    gc_before = (timings or {}).get("grid_cpu_s", 0.0)
    built = _grids_for(lens, z, centre, [(st.at_level(k), hi_disk_radius_arcsec(r_max, st.tail_fraction),
                                          cache_key if what == "level" else None) for k, _, r_max, what in plan],
                       cosmo, timings, grid_cache)
    for (k, ss, r_max, what), (g, table) in zip(plan, built):
        mu[ss] = table.magnifications({key: v[ss] for key, v in p.items()})
        info.append({"level": int(k), "kind": what, "rd_max_arcsec": float(r_max), "pixel_arcsec": g.pixel_arcsec,
                     "radius_arcsec": g.radius_arcsec, "n_pixels": g.n_pixels, "n_rays": g.n_rays,
                     "n_draws": int(ss.size), "mean_rays_per_draw": float(np.mean(table.rays_within_tail(rd[ss]))),
                     "search_half_size_arcsec": g.settings.search_half_size_arcsec})
    if timings is not None:
        total = time.perf_counter() - t0
        timings["mu_s"] = timings.get("mu_s", 0.0) + total - (timings.get("grid_s", 0.0) - g_before)
        timings["mu_cpu_s"] = timings.get("mu_cpu_s", 0.0) + time.process_time() - c0 - (
            timings.get("grid_cpu_s", 0.0) - gc_before)
        timings["n_draws"] = timings.get("n_draws", 0) + n
        k_after = compile_stats()
        timings["compile_s"] = timings.get("compile_s", 0.0) + k_after["compile_s"] - k_before["compile_s"]
        timings["n_compiles"] = timings.get("n_compiles", 0) + k_after["compiles"] - k_before["compiles"]
    if not (np.all(np.isfinite(mu)) and np.all(mu > 0)):
        bad = int(np.argmax(~(np.isfinite(mu) & (mu > 0))))
        raise InputError(f"ray tracing gave mu = {mu[bad]!r} for draw {bad}: the disk left the traced region or "
                         f"the lens model is not finite there")
    return {"mu": mu, "r_d_kpc": rd * kpa, "grids": info, "tabulation": tab}


def prepare_level_grids(lens, z: float, centre, settings: GridSettings | None = None,
                        cosmology: Cosmology | None = None, nuisance: NuisancePriors | None = None, *, cache_key,
                        log_mhi_range, q_min: float | None = None, rc_range=None, grid_cache: dict | None = None,
                        timings: dict | None = None, tabulation: LensTabulation | None = None) -> list[int]:
    """Build now every level grid :func:`magnify_draws` can use for disks of ``log_mhi_range`` (R_c in
    ``rc_range`` or the prior's +-6 sigma, axis ratios down to ``q_min``), as it would on demand (through the
    lens's table where ``tabulation`` asks for one, as :func:`magnify_draws` does); returns the levels. Levels run
    from that of the largest face-on disk to that of the smallest disk at ``q_min``."""
    st = settings or GridSettings()
    cosmo = cosmology or default_cosmology()
    nz = nuisance or NuisancePriors()
    kpa = float(cosmo.kpc_per_arcsec(z))
    rd_lo, rd_hi = (v / kpa for v in rd_range_kpc(float(log_mhi_range[0]), float(log_mhi_range[1]),
                                                    *ln_rc_bounds(nz, rc_range)))
    q_lo = Q_MIN if q_min is None else max(float(q_min), Q_MIN)
    lens, _, cache_key = _traced_lens(lens, z, centre, rd_hi, st, cosmo, tabulation, timings, cache_key)
    k0, k1 = int(st.pixel_levels(rd_hi, 1.0)), int(st.pixel_levels(rd_lo, q_lo))
    for k in range(k0, k1 + 1):
        radius = hi_disk_radius_arcsec(_level_rd_max(k, rd_hi, q_lo, st) * (1 + 1e-9), st.tail_fraction)
        level_grid(lens, z, centre, radius, st.at_level(k), cosmo, cache_key, timings, grid_cache)
    return list(range(k0, k1 + 1))


def source_q_min(source: Source | None) -> float:
    """Smallest axis ratio cos i the inclination prior of ``source`` produces within 4 sigma (hi.disk.Q_MIN
    for free orientations or when the range reaches edge-on); sizes the pixel-level grids."""
    if source is None or source.inc_deg is None:
        return Q_MIN
    top = float(source.inc_deg) + _INC_NSIGMA * float(source.inc_sigma_deg)
    return Q_MIN if top >= 90.0 else max(Q_MIN, math.cos(math.radians(top)))
