"""Mock population samples: :func:`gaussian_emulator` (an exact, analytic p(log mu | log M_HI) for tests and the
SBC), :func:`mock_sample` (one population drawn through the model's own generative story, the magnifications from
any sampler), :func:`noise_for_hours` (the MeerKAT flux noise of an integration) and :func:`simulate_population`
(end to end behind a lens: positions, simulations + emulators, FRESH ray-traced truths, table and emulators on
disk, used by ``hilens population simulate``).

The generative story (that of :mod:`.model`, so that the model is exactly right for its own mocks):

1. the catalogue's lensing-corrected stellar mass m_j = log M*_im - log10 mu_im ~ Normal(``mstar_mean``,
   ``mstar_sd``) (default Normal(10.0, 0.5) [log10 Msun], an assumption standing for an optically selected
   target list, not a measured mass function), and the true log M*_j ~ Normal(m_j, s_j) with s_j the errors in
   quadrature (the model's M* term read generatively);
2. log M_HI,j = alpha + beta (log M*_j - 10) + gamma log10(1 + z_j) + sigma Normal(0, 1);
3. log mu_j from the source's lens-model mixture (emulator draws) or from fresh ray tracing;
4. S_j = mu_j M_HI,j / (49.7 D_L^2) (METHOD.md "Forward model"), S0_j = S_j + sigma_j Normal(0, 1), with sigma_j
   fixed before the truth is drawn (from the observing time, or S_ref,j / snr with S_ref,j the flux the
   hyperprior-mean relation predicts at m_j and the median mu: so the noise carries no information on the truth);
   with ``limit_nsigma`` = n, S0_j < n sigma_j is published as the upper limit S_lim = n sigma_j.
"""
from __future__ import annotations

import math

import jax
import numpy as np

from .. import random as hrandom
from ..calibration import prepare_emulator
from ..calibration.util import to_jsonable
from ..cosmology import Cosmology, default_cosmology
from ..emulator import Emulator, clamped_knots, min_simulated_draws
from ..errors import InputError
from ..observe import observing_time_hours
from ..outputs import check_output_dir, write_text_atomic
from ..raytrace import FAST_GRID_SETTINGS
from ..simulate import ForwardModel, SimulationConfig, fresh_key, load_lens_cached
from ..sources import Source
from .model import LOG_MSTAR_PIVOT, Hyperpriors, check_relation
from .table import PopulationSample, write_population_table


def gaussian_emulator(mean_log_mu: float, sd_log_mu: float, *, slope_per_dex: float = 0.0,
                      mhi_range=(7.0, 11.5), z_source: float = 1.0, name: str = "gaussian", n_interior: int = 2,
                      degree: int = 3) -> Emulator:
    """An :class:`Emulator` whose p(log10 mu | log10 M_HI) is exactly Normal(mean + slope (x - x_mid), sd) [dex].

    One component; the mean is linear in x = log10 M_HI over ``mhi_range`` (B-spline coefficients at the Greville
    abscissae reproduce a linear function exactly, de Boor 1978, A Practical Guide to Splines, Ch. IX) and held
    at its edge values outside it (the Emulator's rule). For tests and calibration of the population model.
    """
    if not (sd_log_mu > 0 and math.isfinite(sd_log_mu) and math.isfinite(mean_log_mu)):
        raise InputError(f"mean_log_mu must be finite and sd_log_mu > 0, got {mean_log_mu!r}, {sd_log_mu!r}")
    knots = clamped_knots(int(n_interior), int(degree))
    nb = len(knots) - int(degree) - 1
    greville = np.array([knots[i + 1:i + degree + 1].mean() for i in range(nb)])  # t in [0, 1]
    lo, hi = float(mhi_range[0]), float(mhi_range[1])
    x = lo + greville * (hi - lo)
    mean = float(slope_per_dex) * (x - 0.5 * (lo + hi))
    floor = 1e-4
    return Emulator(np.zeros((nb, 1)), mean[:, None], np.full((nb, 1), math.log(sd_log_mu - floor)), knots,
                    int(degree), lo, hi, float(mean_log_mu), 1.0, floor,
                    {"source": name, "z_source": float(z_source), "lens_model": f"gaussian({mean_log_mu:g}, "
                                                                                f"{sd_log_mu:g})"}, {})


def noise_for_hours(hours, z, band: str = "uhf", width_kms: float = 200.0) -> np.ndarray:
    """Integrated-flux noise sigma_int [Jy Hz] of a MeerKAT integration of ``hours`` at redshift ``z``.

    From :func:`hilens_infer.observe.observing_time_hours`: tau ∝ (R / S)^2, so the time tau_1 for R = 1 at any
    flux S gives sigma_int = S sqrt(tau_1 / hours) (METHOD.md "Observing time (MeerKAT)").
    """
    h, zz = np.broadcast_arrays(np.atleast_1d(np.asarray(hours, float)), np.atleast_1d(np.asarray(z, float)))
    if np.any(~(h > 0)):
        raise InputError(f"hours must be > 0, got {h.tolist()}")
    s_ref = 1.0
    t1 = {float(zi): observing_time_hours(s_ref, float(zi), band=band, snr=1.0, width_kms=width_kms).hours
          for zi in np.unique(zz)}
    t1 = np.array([t1[float(zi)] for zi in zz])
    return s_ref * np.sqrt(t1 / h)


def _sample_emulators(key, emulators, weights, x):
    """One log10 mu per source from its lens-model mixture at x (pick a model by weight, then draw)."""
    out = np.empty(x.size)
    for j in range(x.size):
        emus = emulators[j]
        w = np.full(len(emus), 1.0 / len(emus)) if weights[j] is None else np.asarray(weights[j], float)
        kj = jax.random.fold_in(key, j)
        k = int(jax.random.choice(jax.random.fold_in(kj, 0), len(emus), p=jax.numpy.asarray(w)))
        out[j] = float(np.asarray(emus[k].sample(jax.random.fold_in(kj, 1), np.array([x[j]]), 1)).ravel()[0])
    return out


def _median_log_mu(emulators, x) -> np.ndarray:
    """Per source the mean over its lens models of the median log10 mu at x (evaluated on a 0.05-dex grid per
    distinct emulator and interpolated: one kernel call per emulator instead of one per source)."""
    out = np.empty(len(emulators))
    grids: dict = {}
    xg = np.arange(5.0, 14.0001, 0.05)
    for j, emus in enumerate(emulators):
        vals = []
        for e in emus:
            if id(e) not in grids:
                grids[id(e)] = np.asarray(e.quantiles(xg, np.array([0.5])), float).reshape(-1)
            vals.append(np.interp(x[j], xg, grids[id(e)]))
        out[j] = float(np.mean(vals))
    return out


def mock_sample(key, emulators, z, relation, *, weights=None, names=None, hyper: Hyperpriors | None = None,
                mstar_mean: float = 10.0, mstar_sd: float = 0.5, err_log_mstar: float = 0.1, mu_im=None,
                err_mu_frac: float = 0.1, snr: float | None = 5.0, sigma_jyhz=None, limit_nsigma: float | None = None,
                mu_sampler=None, cosmology: Cosmology | None = None, emulator_paths=None,
                mstar_obs=None) -> PopulationSample:
    """One mock population (module docstring, steps 1-4).

    ``emulators``: per source a list of Emulators (used for the median mu of the noise rule and, without
    ``mu_sampler``, for the truth); ``z`` (N,); ``relation``: (alpha, beta, sigma[, gamma]); ``mu_im`` (N,) the
    stellar magnifications (default: the median HI mu at the reference relation); ``sigma_jyhz`` (N,) [Jy Hz]
    overrides ``snr``; ``mu_sampler(key, x) -> mu`` (N,) gives truths instead of the emulators (fresh ray tracing);
    ``mstar_obs`` (N,) [log10 Msun]: given lensing-corrected catalogue masses m_j instead of drawing them.
    The truths are in ``sample.truth`` (``alpha``, ``beta``, ``sigma``, ``gamma``, ``log_mstar``, ``log_mhi``,
    ``log_mu``, ``flux_jyhz``).
    """
    hyper = hyper or Hyperpriors()
    cosmo = cosmology or default_cosmology()
    z = np.asarray(z, float).reshape(-1)
    n = z.size
    if len(emulators) != n:
        raise InputError(f"emulators need one entry per source ({n}), got {len(emulators)}")
    weights = list(weights) if weights is not None else [None] * n
    rel = check_relation(relation)
    alpha, beta, sigma = rel[:3]
    gamma = rel[3] if len(rel) == 4 else 0.0
    k = jax.random.split(key, 6)
    normal = lambda kk, shape: np.asarray(jax.random.normal(kk, shape), float)  # noqa: E731
    m_obs = mstar_mean + mstar_sd * normal(k[0], (n,)) if mstar_obs is None else np.asarray(mstar_obs, float).reshape(n)
    x_ref = hyper.alpha_mean + hyper.beta_mean * (m_obs - LOG_MSTAR_PIVOT)
    y_med = _median_log_mu(emulators, x_ref)
    mu_i = 10.0 ** y_med if mu_im is None else np.asarray(mu_im, float).reshape(-1)
    err_mu = err_mu_frac * mu_i
    s = np.sqrt(err_log_mstar ** 2 + (err_mu / (mu_i * math.log(10.0))) ** 2)
    log_mstar = m_obs + s * normal(k[1], (n,))
    # log M_HI = alpha + beta (log M* - 10) + gamma log10(1 + z) + sigma eps (the model's relation)
    x = alpha + beta * (log_mstar - LOG_MSTAR_PIVOT) + gamma * np.log10(1.0 + z) + sigma * normal(k[2], (n,))
    if mu_sampler is None:
        y = _sample_emulators(k[3], emulators, weights, x)
    else:
        y = np.log10(np.asarray(mu_sampler(k[3], x), float).reshape(-1))
    log_c = np.array([cosmo.log_flux_constant(float(zi)) for zi in z])
    flux = 10.0 ** (x + y - log_c)  # S = mu M_HI / (49.7 D_L^2)
    if sigma_jyhz is not None:
        sg = np.broadcast_to(np.asarray(sigma_jyhz, float), (n,)).copy()
    else:
        if snr is None or not snr > 0:
            raise InputError(f"give snr > 0 or sigma_jyhz, got snr={snr!r}")
        sg = 10.0 ** (x_ref + y_med - log_c) / float(snr)
    s0 = flux + sg * normal(k[4], (n,))
    up = np.zeros(n, bool)
    if limit_nsigma is not None:
        up = s0 < float(limit_nsigma) * sg
        s0 = np.where(up, float(limit_nsigma) * sg, s0)
    names = list(names) if names is not None else [f"mock{j:04d}" for j in range(n)]
    truth = {"alpha": alpha, "beta": beta, "sigma": sigma, "gamma": gamma, "log_mstar": log_mstar, "log_mhi": x,
             "log_mu": y, "flux_jyhz": flux}
    return PopulationSample(names, [list(e) for e in emulators], weights, s0, sg, up, m_obs + np.log10(mu_i),
                            np.full(n, float(err_log_mstar)), mu_i, err_mu, z, emulator_paths, truth)


def draw_relation(key, hyper: Hyperpriors, fit_gamma: bool = False) -> tuple:
    """(alpha, beta, sigma, gamma) drawn from the hyperpriors (gamma = 0 unless ``fit_gamma``)."""
    k = jax.random.split(key, 4)
    a = hyper.alpha_mean + hyper.alpha_sd * float(jax.random.normal(k[0]))
    b = hyper.beta_mean + hyper.beta_sd * float(jax.random.normal(k[1]))
    s = hyper.sigma_scale * abs(float(jax.random.normal(k[2])))
    g = hyper.gamma_mean + hyper.gamma_sd * float(jax.random.normal(k[3])) if fit_gamma else 0.0
    return a, b, s, g


#: default source-plane positions [arcsec from the lens frame's origin, x East, y North]: radii 3-14" at one
#: position angle, so that the HI magnifications range from strong (near the caustics of a cluster core) to weak
DEFAULT_POSITIONS = ((2.0, 2.5), (3.5, 5.0), (6.0, 8.0), (10.0, 10.0))


def simulate_population(lens_spec: str, n_sources: int, relation, out_dir, *, z: float = 1.0, snr: float | None = 5.0,
                        hours: float | None = None, band: str = "uhf", positions=DEFAULT_POSITIONS, draws: int = 1500,
                        limit_nsigma: float | None = None, seed: int = 0, mstar_mean: float = 10.0,
                        mstar_sd: float = 0.5, err_log_mstar: float = 0.1, err_mu_frac: float = 0.1,
                        mhi_prior: str = "uniform:7.5,11", progress=None) -> dict:
    """A mock population behind ``lens_spec``, end to end, written to ``out_dir`` (``hilens population simulate``).

    Per source-plane position (``positions``, arcsec in the lens frame): ``draws`` ray-traced HI disks
    (:func:`hilens_infer.calibration.prepare_emulator`, fast grid settings, uniform ``mhi_prior``) and the emulator
    fitted to them (``emulators/posK.json``). Sources are assigned to positions in turn; their truths follow
    the module docstring with the magnification of a FRESH ray-traced disk at the source's true M_HI
    (:class:`hilens_infer.calibration.ForwardModel`, never the emulator), mu_im the median HI mu (10 % error).
    Noise: ``hours`` of MeerKAT ``band`` (:func:`noise_for_hours`) if given, else ``snr`` at the hyperprior-mean
    relation. Writes ``table.csv`` (:func:`~.table.write_population_table`) and ``truth.json``; returns
    ``sample``, ``table``, ``emulators`` (paths) and ``timings`` [s].
    """
    import json
    import time

    say = progress or (lambda m: None)
    # every argument checked before the output folder is touched or anything traced
    if int(n_sources) < 1:
        raise InputError(f"n_sources must be >= 1, got {n_sources}")
    check_relation(relation)
    if int(draws) < min_simulated_draws():
        raise InputError(f"draws must be >= {min_simulated_draws()} per position (what the emulator fit needs "
                         f"once 20 % are held out for its validation), got {draws}")
    out = check_output_dir(out_dir, "--out")
    (out / "emulators").mkdir(exist_ok=True)
    lens = load_lens_cached(str(lens_spec), None, None)
    t0 = time.perf_counter()
    emus, fms, paths = [], [], []
    for k, (x, y) in enumerate(positions):
        ra, dec = lens.frame.to_radec(float(x), float(y))
        src = Source(name=f"pos{k}", z=float(z), ra_deg=float(ra), dec_deg=float(dec))
        cfg = SimulationConfig(n=int(draws), prior=mhi_prior, chunk=int(draws), seed=int(seed) + k,
                               settings=FAST_GRID_SETTINGS)
        r = prepare_emulator(src, str(lens_spec), config=cfg)
        p = out / "emulators" / f"pos{k}.json"
        r["emulator"].save(p)
        emus.append(r["emulator"])
        fms.append(ForwardModel(src, str(lens_spec), cfg))
        paths.append(str(p))
        say(f"position {k} ({x:g}, {y:g}) arcsec: {draws} draws, emulator max |dq| = "
            f"{r['validation'].max_abs_diff:.3f} dex")
    t1 = time.perf_counter()
    n = int(n_sources)
    pos_of = np.arange(n) % len(positions)

    def mu_sampler(key, x):
        mu = np.empty(n)
        for k, fm in enumerate(fms):
            idx = np.flatnonzero(pos_of == k)
            if idx.size:
                mu[idx] = fm.draw(jax.random.fold_in(fresh_key(int(seed)), k), x[idx])["mu"]
        return mu

    zz = np.full(n, float(z))
    sg = noise_for_hours(float(hours), zz, band) if hours is not None else None
    sample = mock_sample(hrandom.key(int(seed)), [[emus[k]] for k in pos_of], zz, relation, snr=snr,
                         sigma_jyhz=sg, limit_nsigma=limit_nsigma, mu_sampler=mu_sampler, mstar_mean=mstar_mean,
                         mstar_sd=mstar_sd, err_log_mstar=err_log_mstar, err_mu_frac=err_mu_frac,
                         names=[f"src{j:04d}_pos{pos_of[j]}" for j in range(n)],
                         emulator_paths=[[paths[k]] for k in pos_of])
    t2 = time.perf_counter()
    table = write_population_table(sample, out / "table.csv")
    truth = {**{k: v for k, v in sample.truth.items()}, "source": sample.names, "lens": str(lens_spec),
             "positions_arcsec": [list(p) for p in positions], "draws_per_position": int(draws), "seed": int(seed),
             "noise": {"hours": hours, "band": band} if hours is not None else {"snr": snr},
             "limit_nsigma": limit_nsigma}
    write_text_atomic(out / "truth.json", json.dumps(to_jsonable(truth), indent=1))
    return {"sample": sample, "table": table, "emulators": paths,
            "timings": {"emulators_s": t1 - t0, "truths_s": t2 - t1}}
