"""Fitting the population model: :func:`fit_population` (NUTS -> ArviZ InferenceData), :func:`summarize`
(population parameters and every source's shrunk log M_HI and log mu), :func:`population_json` (the CLI's
``--json`` numbers). Its figures are in :mod:`hilens_infer.plots.population`.
"""
from __future__ import annotations

import time
from functools import lru_cache, partial

import jax
import numpy as np

from .. import random as hrandom
from ..errors import InputError
from ..infer.sampler import runner_key
from ..jaxcache import run_stored
from .likelihood import (LOG_MHI_GRID, LikelihoodTables, draw_log_mhi, draw_log_mu, likelihood_tables,
                         marginal_log_l, replicate_fluxes)
from .model import (LOG_MSTAR_PIVOT, Hyperpriors, PopulationData, population_model, population_model_marginal,
                    relation_mean_sd)
from .table import PopulationSample

POP_PARAMS = ("alpha", "beta", "sigma")
PARAMETRISATIONS = ("marginal", "noncentred")
_QS = (50.0, 16.0, 84.0, 2.5, 97.5)


def tables_for(sample: PopulationSample, *, grid=LOG_MHI_GRID, cosmology=None) -> LikelihoodTables:
    """The likelihood tables (:func:`~.likelihood.likelihood_tables`) of ``sample``'s sources."""
    return likelihood_tables(sample.emulators, sample.weights, sample.flux_jyhz, sample.sigma_jyhz,
                             sample.upper_limit, sample.z, cosmology=cosmology, grid=grid)


def population_data(sample: PopulationSample, tables: LikelihoodTables) -> PopulationData:
    """:class:`PopulationData` of ``sample`` on its ``tables``."""
    import jax.numpy as jnp

    m, s = sample.mstar_prior()
    xg = tables.x_grid
    return PopulationData(float(xg[0]), float(xg[1] - xg[0]), jnp.asarray(tables.log_l), jnp.asarray(m),
                          jnp.asarray(s), jnp.asarray(np.log10(1.0 + sample.z)))


@lru_cache(maxsize=8)
def _runner(parametrisation: str, fit_gamma: bool, num_warmup: int, num_samples: int, target_accept_prob: float,
            max_tree_depth: int):
    """jit(vmap over lanes) of NUTS (Hoffman & Gelman 2014; NumPyro's iterative tree building, Stan's windowed
    warmup), one lane per (population, chain), each with its own data, step size and mass matrix (dense for the
    3-4 dimensional marginal model, diagonal for the non-centred one). Cached per configuration: compiling costs
    5-20 s on 2 cores, so later fits (and SBC batches) of the same shapes start at once."""
    from numpyro.infer.hmc import hmc
    from numpyro.infer.util import constrain_fn, potential_energy

    base = population_model_marginal if parametrisation == "marginal" else population_model
    model = partial(base, fit_gamma=fit_gamma)  # static: a traced flag cannot switch a sample site
    dense = parametrisation == "marginal"

    def pe_gen(data, hyper):
        return partial(potential_energy, model, (data, hyper), {})

    init_kernel, sample_kernel = hmc(potential_fn_gen=pe_gen, algo="NUTS")

    def one_lane(k, z0, data, hyper):
        st = init_kernel(z0, num_warmup, dense_mass=dense, target_accept_prob=target_accept_prob,
                         max_tree_depth=max_tree_depth, model_args=(data, hyper), rng_key=k)

        # warmup and sampling in one scan (the kernel adapts while its step counter is below num_warmup): the NUTS
        # step is traced, lowered and compiled once instead of twice; the warmup steps' outputs are dropped
        def step(st, _):
            st = sample_kernel(st, model_args=(data, hyper))
            return st, (st.z, st.diverging, st.num_steps)

        _, tr = jax.lax.scan(step, st, None, length=num_warmup + num_samples)
        z_tr, div, nsteps = jax.tree_util.tree_map(lambda a: a[num_warmup:], tr)
        sites = jax.vmap(lambda zz: constrain_fn(model, (data, hyper), {}, zz, return_deterministic=True))(z_tr)
        return sites, div, nsteps

    return jax.jit(jax.vmap(one_lane))


def _init_points(key, hyper: Hyperpriors, n_lanes: int, n_src: int, parametrisation: str, fit_gamma: bool):
    """Unconstrained starting points per lane: the hyperprior means (sigma at 0.6 of its scale; log for its
    positivity transform) and standard-normal latents at 0, jittered by 0.1 (0.3 for the latents)."""
    import jax.numpy as jnp

    ks = jax.random.split(key, 5)
    jit = lambda k, shape, sc: sc * jax.random.normal(k, shape)  # noqa: E731
    z = {"alpha": hyper.alpha_mean + jit(ks[0], (n_lanes,), 0.1 * hyper.alpha_sd),
         "beta": hyper.beta_mean + jit(ks[1], (n_lanes,), 0.1 * hyper.beta_sd),
         "sigma": jnp.log(0.6 * hyper.sigma_scale) + jit(ks[2], (n_lanes,), 0.1)}
    if fit_gamma:
        z["gamma"] = hyper.gamma_mean + jit(ks[3], (n_lanes,), 0.1 * hyper.gamma_sd)
    if parametrisation == "noncentred":
        z["xi"] = jit(ks[4], (n_lanes, n_src), 0.3)
        z["eta"] = jit(jax.random.fold_in(ks[4], 1), (n_lanes, n_src), 0.3)
    return z


def run_nuts(datas, hyper: Hyperpriors, *, fit_gamma: bool = False, num_warmup: int = 1000,
             num_samples: int = 1000, num_chains: int = 2, seed: int = 0, target_accept_prob: float = 0.9,
             max_tree_depth: int = 8, parametrisation: str = "marginal") -> dict:
    """NUTS on :func:`~.model.population_model_marginal` (``"marginal"``) or :func:`~.model.population_model`
    (``"noncentred"``) for one :class:`PopulationData` or a list of them with the same shapes (P populations run
    as P x ``num_chains`` vmapped lanes of one compiled call).

    Returns ``sites`` {name: (P, C, D, ...)} (sampled and deterministic sites), ``diverging`` and ``num_steps``
    (P, C, D) as NumPy arrays.
    """
    import jax.numpy as jnp

    if parametrisation not in PARAMETRISATIONS:
        raise InputError(f"parametrisation must be one of {PARAMETRISATIONS}, got {parametrisation!r}")
    for name, v in (("num_warmup", num_warmup), ("num_samples", num_samples), ("num_chains", num_chains)):
        if int(v) < 1:
            raise InputError(f"{name} must be >= 1, got {v!r}")
    datas = [datas] if isinstance(datas, PopulationData) else list(datas)
    n_pop, c = len(datas), int(num_chains)
    shapes = {d.log_l.shape for d in datas}
    if len(shapes) != 1:
        raise InputError(f"populations of one call need the same number of sources and grid, got {sorted(shapes)}")
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.repeat(jnp.stack([jnp.asarray(x) for x in xs]), c, axis=0),
                                     *datas)
    ha = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n_pop * c,)), hyper.arrays())
    key = hrandom.key(int(seed))
    z0 = _init_points(jax.random.fold_in(key, 1), hyper, n_pop * c, datas[0].log_l.shape[0], parametrisation,
                      fit_gamma)
    cfg = (parametrisation, bool(fit_gamma), int(num_warmup), int(num_samples), float(target_accept_prob),
           int(max_tree_depth))
    # the compiled NUTS program kept on disk (jaxcache.run_stored): a later process of the same shapes loads it
    # instead of tracing (~5 s), lowering and compiling it again
    sites, div, nsteps = run_stored("population-nuts", _runner(*cfg), jax.random.split(key, n_pop * c), z0, stacked,
                                    ha, key=runner_key(cfg))
    r = lambda a: np.asarray(a).reshape((n_pop, c) + np.asarray(a).shape[1:])  # noqa: E731
    return {"sites": {k: r(v) for k, v in sites.items()}, "diverging": r(div), "num_steps": r(nsteps)}


def fit_population(sample: PopulationSample, hyper: Hyperpriors | None = None, *, fit_gamma: bool = False,
                   num_warmup: int = 1000, num_samples: int = 1000, num_chains: int = 2, seed: int = 0,
                   target_accept_prob: float = 0.9, max_tree_depth: int = 8, tables: LikelihoodTables | None = None,
                   cosmology=None, log_mu: bool = True, parametrisation: str = "marginal", pointwise: bool = True):
    """Posterior of the population relation and of every source (module docstring of :mod:`.model`).

    Returns an ArviZ InferenceData: posterior ``alpha`` [log10 Msun at log M* = 10], ``beta``, ``sigma`` [dex]
    (``gamma`` with ``fit_gamma``), per source ``log_mhi`` and ``log_mstar`` [log10 Msun] and, with ``log_mu``,
    ``log_mu`` (drawn from p(log mu | log M_HI, S0) per posterior draw, :func:`~.likelihood.draw_log_mu`);
    sample_stats ``diverging``; constant_data with the inputs; observed_data ``flux_obs`` [Jy Hz] with, per
    posterior draw and source, ``log_likelihood`` (log p(S0_j | population parameters)) and ``posterior_predictive``
    (a new source's flux) of the same name (:func:`pointwise_terms`; for ``az.loo``, ``az.compare``, ``az.plot_ppc``,
    docs/inference-files.md; ``pointwise=False`` leaves these two groups out, which saves ~4 s per 1000 draws at
    N = 500); attrs with the hyperpriors and timings [s].
    ``parametrisation``: ``"marginal"`` (default; per-source latents integrated out, then drawn exactly per
    posterior draw) or ``"noncentred"`` (per-source latents sampled by NUTS); :mod:`.model` docstring.
    """
    import arviz as az

    hyper = hyper or Hyperpriors()
    t0 = time.perf_counter()
    tab = tables if tables is not None else tables_for(sample, cosmology=cosmology)
    if tab.n != sample.n:
        raise InputError(f"tables hold {tab.n} sources, the sample {sample.n}")
    data = population_data(sample, tab)
    t1 = time.perf_counter()
    run = run_nuts(data, hyper, fit_gamma=fit_gamma, num_warmup=num_warmup, num_samples=num_samples,
                   num_chains=num_chains, seed=seed, target_accept_prob=target_accept_prob,
                   max_tree_depth=max_tree_depth, parametrisation=parametrisation)
    s = {k: v[0] for k, v in run["sites"].items()}
    t2 = time.perf_counter()
    post = {k: np.asarray(s[k]) for k in POP_PARAMS + (("gamma",) if fit_gamma else ())}
    if parametrisation == "marginal":
        post["log_mhi"], post["log_mstar"] = _draw_sources(jax.random.fold_in(hrandom.key(int(seed)), 2),
                                                           data, post)
    else:
        post["log_mhi"] = np.asarray(s["log_mhi"])
        post["log_mstar"] = np.asarray(s["log_mstar"])
    if log_mu:
        x = post["log_mhi"]  # (C, D, N)
        c, d, n = x.shape
        y = draw_log_mu(jax.random.fold_in(hrandom.key(int(seed)), 1), tab,
                        np.moveaxis(x, -1, 0).reshape(n, c * d))
        post["log_mu"] = np.moveaxis(y.reshape(n, c, d), 0, -1)
    t3 = time.perf_counter()
    div = run["diverging"][0]
    m, sd = sample.mstar_prior()
    const = {"flux_jyhz": sample.flux_jyhz, "sigma_jyhz": sample.sigma_jyhz,
             "upper_limit": sample.upper_limit.astype(np.int8), "z": sample.z, "mstar_prior_mean": m,
             "mstar_prior_sd": sd}
    groups = {}
    if pointwise:
        log_lik, flux_rep = pointwise_terms(jax.random.fold_in(hrandom.key(int(seed)), 3), data, tab, post,
                                       sample.sigma_jyhz)
        groups = {"log_likelihood": {"flux_obs": log_lik}, "posterior_predictive": {"flux_obs": flux_rep}}
    t4 = time.perf_counter()
    idata = az.from_dict(posterior=post, sample_stats={"diverging": div}, constant_data=const,
                         observed_data={"flux_obs": np.asarray(sample.flux_jyhz, float)}, **groups,
                         coords={"source": list(sample.names)},
                         dims={"log_mhi": ["source"], "log_mstar": ["source"], "log_mu": ["source"],
                               "flux_obs": ["source"], **{k: ["source"] for k in const}})
    attrs = {"model": "hilens population (hierarchical HI-stellar mass relation)", "pivot_log_mstar": LOG_MSTAR_PIVOT,
             "fit_gamma": int(bool(fit_gamma)), "num_warmup": int(num_warmup), "num_samples": int(num_samples),
             "num_chains": int(num_chains), "seed": int(seed), "target_accept_prob": float(target_accept_prob),
             "parametrisation": parametrisation, "tables_s": t1 - t0, "nuts_s": t2 - t1, "log_mu_s": t3 - t2,
             "pointwise_s": t4 - t3,
             "log_likelihood": "per source log p(S0_j | alpha, beta, sigma[, gamma]) = log int L_j(x) "
                               "Normal(x | mean_j, tau_j) dx (log M_HI, log M*, log mu integrated out)",
             **{f"hyperprior_{k}": v for k, v in hyper.describe().items()}}
    idata.posterior.attrs.update(attrs)
    return idata


@jax.jit
def _marginal_block(data: PopulationData, params):
    """log ∫ L_j(x) Normal(x | mean_j, tau_j) dx (:func:`~.likelihood.marginal_log_l`) for a block of draws,
    ``params`` (B, 4) = (alpha, beta, sigma, gamma) -> (B, N); jitted (eager, it is ~6x slower)."""
    m, sd = relation_mean_sd(data, *(params[:, i][:, None] for i in range(4)))
    return marginal_log_l(data.x_lo, data.dx, data.log_l, m, sd)


def pointwise_terms(key, data: PopulationData, tab: LikelihoodTables, post: dict, sigma_jyhz, max_cells: int = 2 ** 24):
    """ArviZ's ``log_likelihood`` and ``posterior_predictive`` of a population fit, each (C, D, N).

    log_likelihood: per source and posterior draw, log p(S0_j | alpha, beta, sigma[, gamma]) =
    log ∫ L_j(x) Normal(x | mean_j, tau_j) dx + the tables' ``log_l_offset`` (the source's own log M_HI, log M*
    and log mu integrated out, :func:`~.likelihood.marginal_log_l`; an absolute log density in 1/(Jy Hz), or a
    log probability for an upper limit), so that ``az.loo`` leaves out one source at a time. posterior_predictive:
    the flux a new source like j would give (:func:`~.likelihood.replicate_fluxes`). Draws are taken in blocks of
    at most ``max_cells`` (draws x sources x grid nodes) so that N = 500 stays within memory.
    """
    import jax.numpy as jnp

    a = np.asarray(post["alpha"], float)
    shape = a.shape  # (C, D)
    flat = {k: np.asarray(post[k], float).reshape(-1) for k in ("alpha", "beta", "sigma")}
    g = np.asarray(post["gamma"], float).reshape(-1) if "gamma" in post else np.zeros_like(flat["alpha"])
    n, n_x = data.log_l.shape
    offset = np.zeros(n) if tab.log_l_offset is None else np.asarray(tab.log_l_offset, float)
    n_draw = flat["alpha"].size
    step = min(n_draw, max(1, int(max_cells // max(1, n * n_x))))
    ll = np.empty((n_draw, n))
    params = np.stack([flat["alpha"], flat["beta"], flat["sigma"], g], axis=1)  # (CD, 4)
    for i0 in range(0, n_draw, step):
        blk = params[i0:i0 + step]
        k = blk.shape[0]
        if k < step:  # one compiled shape: pad the last block with its last row
            blk = np.concatenate([blk, np.repeat(blk[-1:], step - k, axis=0)])
        ll[i0:i0 + k] = np.asarray(_marginal_block(data, jnp.asarray(blk)))[:k] + offset[None]
    m, sd = relation_mean_sd(data, *(jnp.asarray(params[:, i])[:, None] for i in range(4)))
    rep = replicate_fluxes(key, tab, np.asarray(m).T, np.asarray(sd).T, sigma_jyhz)  # (N, CD)
    return ll.reshape(shape + (n,)), rep.T.reshape(shape + (n,))


def _draw_sources(key, data: PopulationData, post: dict):
    """Per posterior draw, log M_HI,j from L_j(x) Normal(x | mean_j, sd_j) and then log M*_j | log M_HI,j from the
    Gaussian conditional (mean m + beta s^2 (x - mean_j) / sd_j^2, variance s^2 sigma^2 / sd_j^2; the bivariate
    normal of :mod:`.model`'s two steps). Returns two (C, D, N) arrays [log10 Msun]."""
    import jax.numpy as jnp

    a, b, sg = (jnp.asarray(post[k]).reshape(-1) for k in ("alpha", "beta", "sigma"))
    g = jnp.asarray(post["gamma"]).reshape(-1) if "gamma" in post else jnp.zeros_like(a)
    m_, s_, lz = data.mstar_mean[:, None], data.mstar_sd[:, None], data.log1pz[:, None]
    mean = a[None] + b[None] * (m_ - LOG_MSTAR_PIVOT) + g[None] * lz  # (N, CD)
    sd = jnp.sqrt(b[None] ** 2 * s_ ** 2 + sg[None] ** 2)
    k1, k2 = jax.random.split(key)
    x = draw_log_mhi(k1, data.x_lo, data.dx, data.log_l, mean, sd)
    cm = m_ + b[None] * s_ ** 2 * (x - mean) / sd ** 2
    cs = s_ * sg[None] / sd
    ms = cm + cs * jax.random.normal(k2, cm.shape)
    shape = np.asarray(post["alpha"]).shape
    to = lambda v: np.moveaxis(np.asarray(v), 0, -1).reshape(shape + (v.shape[0],))  # noqa: E731
    return to(x), to(ms)


def _q(a) -> dict:
    v = np.percentile(np.asarray(a).ravel(), _QS)
    return {"median": float(v[0]), "lo68": float(v[1]), "hi68": float(v[2]), "lo95": float(v[3]),
            "hi95": float(v[4])}


def summarize(idata) -> dict:
    """Population and per-source summaries of a :func:`fit_population` result.

    ``population``: for each of alpha, beta, sigma (and gamma) the median, lo68/hi68 (16/84 %), lo95/hi95
    (2.5/97.5 %), ``r_hat`` and ``ess_bulk``; ``n_divergent``; ``sources``: per source its name and the same
    quantiles of the shrunk ``log_mhi`` and (if drawn) ``log_mu`` [dex] under ``log_mhi_*`` / ``log_mu_*`` keys.
    """
    import arviz as az

    post = idata.posterior
    names = [k for k in ("alpha", "beta", "sigma", "gamma") if k in post]
    rhat = az.rhat(post[names])
    ess = az.ess(post[names], method="bulk")
    pop = {k: {**_q(post[k].values), "r_hat": float(rhat[k].values), "ess_bulk": float(ess[k].values)}
           for k in names}
    out = {"population": pop, "n_divergent": int(np.asarray(idata.sample_stats["diverging"].values).sum()),
           "sources": []}
    x = np.asarray(post["log_mhi"].values)
    y = np.asarray(post["log_mu"].values) if "log_mu" in post else None
    for i, s in enumerate(post["source"].values):
        row = {"source": str(s), **{f"log_mhi_{k}": v for k, v in _q(x[..., i]).items()}}
        if y is not None:
            row.update({f"log_mu_{k}": v for k, v in _q(y[..., i]).items()})
        out["sources"].append(row)
    return out


def population_json(idata) -> dict:
    """The ``--json`` numbers: ``alpha_median``, ``alpha_lo68``, ``alpha_hi68``, ``alpha_lo95``, ``alpha_hi95`` and
    the same for beta, sigma (and gamma), plus ``n_sources`` and ``n_divergent``."""
    s = summarize(idata)
    out = {f"{k}_{q}": v[q] for k, v in s["population"].items() for q in ("median", "lo68", "hi68", "lo95", "hi95")}
    out["n_sources"] = len(s["sources"])
    out["n_divergent"] = s["n_divergent"]
    return out

