"""The reconstruction entry points: :func:`reconstruct` (one source) and :func:`reconstruct_many` (NUTS over
many sources, with the "auto" parametrisation's reruns), and the assembly of their ArviZ InferenceData (merged
draws and sample stats, constant data, the emulator-range check).
"""
from __future__ import annotations

import json
import logging
import warnings
from typing import Sequence

import jax
import numpy as np

from .. import random as hrandom
from .._version import __version__
from ..cosmology import Cosmology
from ..emulator import Emulator
from ..errors import EmulatorWarning, InputError
from .inputs import SourceInput
from .priors import parse_prior
from .quadrature import quadrature_draws
from .sampler import init_unconstrained, run_lanes, run_prior, to_source_axis
from .stack import Prepared, flux_range, flux_tables, group_axis, prepare, prior_dominated, subset
from .summary import check_convergence

log = logging.getLogger(__name__)


def reconstruct(emulators, flux_jyhz, sigma_jyhz, prior, *, upper_limit: bool = False,
                weights=None, infer_weights: bool = False, z_source: float | None = None, name: str | None = None,
                velocity_convention: str = "rest", **kwargs):
    """Posterior of log10 M_HI for one source from its lensed flux (METHOD.md "Inference").

    ``emulators``: one Emulator per lens model of this source; ``flux_jyhz`` S0 [Jy Hz] (the
    limit when ``upper_limit``); ``sigma_jyhz`` [Jy Hz]; either may be an astropy Quantity or text in another
    flux unit (W m^-2, Jy km/s, mJy km/s, ...), converted by :func:`hilens_infer.units.flux_to_jyhz` at the
    emulators' z_source with ``velocity_convention`` (``"rest"``, ``"optical"`` or ``"radio"``, for velocity-
    integrated fluxes); ``prior``: :class:`LogUniformPrior`,
    :class:`MstarPrior` or a :func:`parse_prior` string; ``weights``: fixed lens-model weights
    (default equal); ``infer_weights``: Dirichlet prior on the weights instead. Other keywords go to
    :func:`reconstruct_many`. Returns ArviZ InferenceData (dim ``source`` of length 1).
    """
    if isinstance(prior, str):
        prior = parse_prior(prior)
    if isinstance(emulators, Emulator):
        emulators = [emulators]
    if infer_weights and weights is not None:
        raise InputError("give either fixed weights or infer_weights=True, not both")
    src = SourceInput(list(emulators), flux_jyhz, sigma_jyhz, prior, upper_limit=upper_limit, weights=weights,
                      name=name, z_source=z_source, velocity_convention=velocity_convention)
    return reconstruct_many([src], infer_weights=infer_weights, **kwargs)


def reconstruct_many(sources: Sequence[SourceInput], *, infer_weights: bool = False, share_weights: bool = True,
                     dirichlet_alpha: float = 1.0, num_chains: int = 4, num_warmup: int = 1000,
                     num_samples: int = 1000, seed: int = 0, target_accept_prob: float = 0.85,
                     max_tree_depth: int = 10, dense_mass: bool = True, parametrisation: str = "auto",
                     num_prior_samples: int = 1000, quantile_iter: int = 20, table_shape=(48, 256), block_lanes: int | None = None,
                     cosmology: Cosmology | None = None, check: bool = True, engine: str = "auto"):
    """Posteriors of log10 M_HI for many sources at once (NUTS or independent draws by quadrature), as one ArviZ
    InferenceData.

    ``engine``: ``"nuts"`` (below), ``"quadrature"`` (fixed lens-model weights only: every source's posterior
    is then two-dimensional, and :func:`~.quadrature.quadrature_draws` gives ``num_chains`` x ``num_samples``
    independent draws of it, exact up to its grids, no Markov chain: the NUTS settings do not apply) or
    ``"auto"`` (default: quadrature unless the weights are inferred, which couples sources and needs NUTS).

    Every source has its own chains (vectorised over sources) unless ``infer_weights`` and
    ``share_weights`` (one set of lens-model weights for all sources, Dirichlet(``dirichlet_alpha``)
    prior): then one joint NUTS runs over the plate of sources. ``parametrisation``: ``"flux"``
    (:func:`hi_mass_model_flux`; ``table_shape`` = (n_e, n_y) of its tables), ``"mass"``
    (:func:`hi_mass_model`, latents log M_HI and the local quantile deviate) or ``"auto"`` (default:
    flux unless the likelihood hardly narrows the prior, see :func:`prior_dominated`; sources whose chains
    diverge are rerun in the other parametrisation and the run with fewer divergences is kept; then sources
    that still miss the r_hat / ESS / divergence thresholds are rerun once with twice the warmup and
    ``target_accept_prob`` >= 0.95, keeping the better run: ``constant_data.convergence_rerun`` marks them). ``block_lanes``: chains
    stepped together (vectorised; default ``num_chains``, i.e. one source's chains); blocks run in
    sequence, split over the local XLA devices. NUTS runs ``num_chains`` x ``num_samples`` draws after ``num_warmup`` adaptation steps. ``check``:
    warn (:class:`~hilens_infer.errors.ConvergenceWarning`) on r_hat > 1.01, bulk/tail ESS < 400 or divergences.

    Groups: ``posterior`` (log_mhi [log10 Msun], log_mu, mu_hi, flux_model [Jy Hz], model_resp and
    model_weights when inferred), ``sample_stats``, ``observed_data`` (flux_obs), ``constant_data``
    (all inputs), ``prior`` and ``prior_predictive`` (from the generative model), ``log_likelihood`` and
    ``posterior_predictive`` (flux_obs per draw and source: :func:`pointwise_log_likelihood`; so that
    ``az.loo``, ``az.compare`` and ``az.plot_ppc`` work, docs/inference-files.md).
    """
    import arviz as az

    for nm, v in (("num_chains", num_chains), ("num_warmup", num_warmup), ("num_samples", num_samples)):
        if int(v) < 1:
            raise InputError(f"{nm} must be >= 1, got {v}")
    if not 0 < float(target_accept_prob) < 1:
        raise InputError(f"target_accept_prob must lie in (0, 1), got {target_accept_prob}")
    if float(dirichlet_alpha) <= 0:
        raise InputError(f"dirichlet_alpha must be > 0, got {dirichlet_alpha}")
    if parametrisation not in ("auto", "flux", "mass"):
        raise InputError(f"parametrisation must be 'auto', 'flux' or 'mass', got {parametrisation!r}")
    if engine not in ENGINES:
        raise InputError(f"engine must be one of {', '.join(map(repr, ENGINES))}, got {engine!r}")
    if engine == "quadrature" and infer_weights:
        raise InputError("engine='quadrature' needs fixed lens-model weights; inferred weights need engine='nuts'")
    sources = [sources] if isinstance(sources, SourceInput) else list(sources)
    prep = prepare(sources, cosmology)
    if engine == "quadrature" or (engine == "auto" and not infer_weights):
        flux_range(prep)  # a flux no mass in the prior support can produce: the same named error as NUTS's
        return _quadrature_idata(sources, prep, int(num_chains), int(num_samples), int(seed),
                                 int(num_prior_samples), cosmology)
    n_src = len(prep.names)
    infer_weights = bool(infer_weights)
    if infer_weights and share_weights and n_src > 1:
        if any(lm != prep.lens_models[0] for lm in prep.lens_models):
            raise InputError("shared inferred weights need the same lens models (names, order) for every source")
        mode = "joint"
    else:
        mode = "independent"
    tables = flux_tables(prep, n_e=int(table_shape[0]), n_y=int(table_shape[1]))
    if parametrisation == "auto":
        use_flux = ~prior_dominated(prep, tables)
        if mode == "joint":
            use_flux[:] = bool(use_flux.any())  # one model for the whole plate
    else:
        use_flux = np.full(n_src, parametrisation == "flux")
    key = hrandom.key(int(seed))
    k_init, k_run, k_prior = jax.random.split(key, 3)
    knots_t = tuple(float(v) for v in prep.knots)
    n_c, n_s = int(num_chains), int(num_samples)
    has_upper = bool(np.any(np.asarray(prep.data.upper)))
    runner_args = (int(num_warmup), n_s, float(target_accept_prob), int(max_tree_depth), bool(dense_mass))

    def run(param, idx, gi, rargs=runner_args):
        """NUTS for sources ``idx`` in one parametrisation: (idx, posterior sites, stats, divergences per group)."""
        mkey = (param, prep.prior_kind, infer_weights, knots_t, prep.degree, float(dirichlet_alpha),
                int(quantile_iter), has_upper)
        args = (subset(prep.data, idx), subset(tables, idx)) if param == "flux" else (subset(prep.data, idx),)
        gargs = group_axis(args, mode)
        n_groups = gargs[0].flux.shape[0]
        init = init_unconstrained(param, prep, idx, jax.random.fold_in(k_init, gi), n_c, mode, infer_weights, tables)
        keys = jax.random.split(jax.random.fold_in(k_run, gi), n_groups * n_c).reshape(n_groups, n_c, -1)
        sites, stats = run_lanes((mkey,) + rargs, keys, init, gargs, n_c if block_lanes is None else block_lanes)
        sites = {k: v for k, v in sites.items() if k in _POSTERIOR_VARS}
        n_div = np.asarray(stats[2]).sum(axis=(1, 2))  # (G,): per source (independent) or the plate (joint)
        return [idx, to_source_axis(sites, mode), stats, n_div]

    parts = []
    for gi, (param, idx) in enumerate((("flux", np.flatnonzero(use_flux)), ("mass", np.flatnonzero(~use_flux)))):
        if idx.size:
            parts.append(run(param, idx, gi))
    if parametrisation == "auto":
        # Divergences mean the geometry defeated the sampler in that parametrisation (flux: steep walls where
        # the prior edges meet the flux coordinate; mass: a likelihood ridge): rerun those sources in the other
        # one and keep, per source, the run with fewer divergences (constant_data.flux_parametrisation says which).
        for gi, part in enumerate(list(parts)):
            idx, _, _, n_div = part
            bad = np.flatnonzero(n_div > 0)
            if bad.size == 0:
                continue
            sub = idx if mode == "joint" else idx[bad]
            was_flux = bool(use_flux[sub[0]])
            redo = run("mass" if was_flux else "flux", sub, gi + 2)
            better = redo[3] < n_div[bad]
            if not better.any():
                continue
            if mode == "independent":
                redo = _keep_sources(redo, sub, np.flatnonzero(better))
            parts.append(redo)
            use_flux[redo[0]] = not was_flux
            log.info("auto parametrisation: %d source(s) rerun as %s (fewer divergences)", len(redo[0]),
                     "mass" if was_flux else "flux")
    retried = np.zeros(n_src, dtype=np.int8)
    if parametrisation == "auto" and check and n_c > 1:
        # r_hat / ESS failures (and divergences left after the switch): rerun those sources once in the
        # parametrisation kept, with twice the warmup and a higher acceptance target, and keep the better run.
        # The draws per chain stay the same, so every source's posterior has one shape.
        retry_args = (2 * int(num_warmup), n_s, max(float(target_accept_prob), 0.95), int(max_tree_depth),
                      bool(dense_mass))
        merged = _merge_sources({i: (pt[0], pt[1]) for i, pt in enumerate(parts)}, n_src, mode)
        n_div_all = np.zeros(n_src)
        for pt in parts:
            n_div_all[pt[0]] = pt[3] if mode == "independent" else pt[3][0]
        score = _convergence_score(merged, n_div_all, n_c)
        bad = np.flatnonzero(score > 0)
        for gi, flag in enumerate((True, False)):
            sub = bad[use_flux[bad] == flag] if mode == "independent" else (np.arange(n_src) if bad.size else bad)
            if mode == "joint" and gi > 0:
                break
            if sub.size == 0:
                continue
            param = "flux" if bool(use_flux[sub[0]]) else "mass"
            redo = run(param, sub, gi + 4, retry_args)
            n_div_new = redo[3] if mode == "independent" else np.full(sub.size, redo[3][0])
            new_score = _convergence_score(redo[1], n_div_new, n_c)
            better = new_score < score[sub]
            if mode == "joint":
                better[:] = bool(new_score.max() < score[sub].max())
            if not better.any():
                continue
            if mode == "independent":
                redo = _keep_sources(redo, sub, np.flatnonzero(better))
            parts.append(redo)
            retried[redo[0]] = 1
            log.info("auto parametrisation: %d source(s) rerun with %d warmup steps and target_accept_prob %.2f "
                     "(r_hat/ESS/divergences)", len(redo[0]), retry_args[0], retry_args[2])
    post_parts = {i: (pt[0], pt[1]) for i, pt in enumerate(parts)}  # later parts override earlier ones
    stat_parts = {i: (pt[0], pt[2]) for i, pt in enumerate(parts)}
    post = _merge_sources(post_parts, n_src, mode)
    stats = _merge_stats(stat_parts, n_src, mode, n_c, n_s)
    # prior and prior predictive from the generative model
    pkey = ("mass", prep.prior_kind, infer_weights, knots_t, prep.degree, float(dirichlet_alpha),
            int(quantile_iter), True, True)
    gargs = group_axis((prep.data,), mode)
    pr = run_prior(pkey, int(num_prior_samples), jax.random.split(k_prior, gargs[0].flux.shape[0]), gargs)
    pr = to_source_axis({k: np.asarray(v)[:, None] for k, v in pr.items()}, mode)
    prior_pred = {"flux_obs": pr.pop("flux_obs")}
    prior_s = {k: v for k, v in pr.items() if k in _POSTERIOR_VARS}
    coords, dims = _coords_dims(prep, mode, stats)
    const = _constant_data(prep)
    const["flux_parametrisation"] = use_flux.astype(np.int8)
    const["convergence_rerun"] = retried
    _const_dims(prep, const, dims)
    attrs = _attrs(prep, int(seed), n_c, n_s, sampler="NUTS", inference_library="numpyro")
    attrs.update({
        "sampling_mode": mode, "num_warmup": int(num_warmup), "infer_weights": int(infer_weights),
        "dirichlet_alpha": float(dirichlet_alpha), "target_accept_prob": float(target_accept_prob),
        "dense_mass": int(bool(dense_mass)), "parametrisation": parametrisation, "engine": "nuts",
    })
    _flux_input_attr(sources, attrs)
    log_lik, post_pred = pointwise_log_likelihood(post["flux_model"], prep.data.flux, prep.data.sigma,
                                                  prep.data.upper, jax.random.fold_in(key, 3))
    idata = az.from_dict(posterior=post, sample_stats=stats, observed_data={"flux_obs": np.asarray(prep.data.flux)},
                         constant_data=const, prior=prior_s, prior_predictive=prior_pred,
                         log_likelihood={"flux_obs": log_lik}, posterior_predictive={"flux_obs": post_pred},
                         coords=coords, dims=dims, attrs=attrs, posterior_attrs=dict(attrs))
    _check_posterior_range(idata, prep)
    if check:
        check_convergence(idata)
    return idata


def _quadrature_idata(sources, prep: Prepared, n_c: int, n_s: int, seed: int, n_prior: int, cosmology):
    """The InferenceData of :func:`reconstruct_many` with ``engine="quadrature"``: per source, n_c x n_s independent
    posterior draws (:func:`~.quadrature.quadrature_draws`) and ``n_prior`` prior draws (log M_HI from the prior,
    log mu from the lens-model mixture at it: the generative model), in the groups and variables of the NUTS
    engine; ``sample_stats`` holds ``lp``, the log posterior density up to a constant."""
    import arviz as az

    def sites(log_mhi, log_mu, resp, c):
        # the posterior's (and the prior's) variables of one source from its (log M_HI, log mu) draws
        return {"log_mhi": log_mhi, "log_mu": log_mu, "mu_hi": 10.0 ** log_mu,
                "flux_model": 10.0 ** (log_mhi + log_mu - c), "model_resp": resp}

    post, prior_s, lp, prior_pred = [], [], [], []
    for i in range(len(prep.names)):
        f, sg, up = float(prep.data.flux[i]), float(prep.data.sigma[i]), bool(prep.data.upper[i])
        rng = hrandom.rng(seed, spawn_key=(i,))
        d = quadrature_draws(prep.emulators[i], f, sg, prep.priors[i], rng, n_c * n_s, weights=prep.weights[i],
                             upper_limit=up, z_source=float(prep.z_source[i]), cosmology=cosmology, n_prior=n_prior)
        c = d["log_flux_constant"]
        post.append({k: v.reshape((n_c, n_s) + v.shape[1:])
                     for k, v in sites(d["log_mhi"], d["log_mu"], d["model_resp"], c).items()})
        lp.append(d["log_density"].reshape(n_c, n_s))
        pr = sites(d["prior_log_mhi"], d["prior_log_mu"], d["prior_model_resp"], c)
        prior_s.append({k: v[None] for k, v in pr.items()})
        prior_pred.append((pr["flux_model"] + sg * rng.standard_normal(n_prior))[None])
    stack = lambda parts: np.stack(parts, axis=2)  # noqa: E731  (chain, draw, source, ...)
    post = {k: stack([p[k] for p in post]) for k in post[0]}
    prior_s = {k: stack([p[k] for p in prior_s]) for k in prior_s[0]}
    stats = {"lp": stack(lp)}
    coords, dims = _coords_dims(prep, "independent", stats)
    const = _constant_data(prep)
    _const_dims(prep, const, dims)
    attrs = _attrs(prep, seed, n_c, n_s, sampler="quadrature (independent draws)", inference_library="hilens_infer")
    attrs.update({"engine": "quadrature", "sampling_mode": "independent", "infer_weights": 0,
                  "quadrature_grid": d["grid"]})
    _flux_input_attr(sources, attrs)
    log_lik, post_pred = pointwise_log_likelihood(post["flux_model"], prep.data.flux, prep.data.sigma,
                                                  prep.data.upper, jax.random.fold_in(hrandom.key(seed), 3))
    idata = az.from_dict(posterior=post, sample_stats=stats, observed_data={"flux_obs": np.asarray(prep.data.flux)},
                         constant_data=const, prior=prior_s, prior_predictive={"flux_obs": stack(prior_pred)},
                         log_likelihood={"flux_obs": log_lik}, posterior_predictive={"flux_obs": post_pred},
                         coords=coords, dims=dims, attrs=attrs, posterior_attrs=dict(attrs))
    _check_posterior_range(idata, prep)
    return idata


def _coords_dims(prep: Prepared, mode: str, stats: dict):
    n_mod = prep.weights.shape[1]
    same_lm = all(lm == prep.lens_models[0] for lm in prep.lens_models)
    coords = {"source": _unique(prep.names),
              "lens_model": prep.lens_models[0] if same_lm else [f"model{j}" for j in range(n_mod)]}
    dims = {k: ["source"] for k in ("log_mhi", "log_mu", "mu_hi", "flux_model", "flux_obs")}
    dims["model_resp"] = ["source", "lens_model"]
    dims["model_weights"] = ["source", "lens_model"] if mode == "independent" else ["lens_model"]
    if mode == "independent":
        for k in stats:
            dims[k] = ["source"]
    return coords, dims


def _const_dims(prep: Prepared, const: dict, dims: dict):
    if not all(lm == prep.lens_models[0] for lm in prep.lens_models):
        const["lens_model_name"] = np.asarray(prep.lens_models, dtype=str)
    for k, v in const.items():
        dims[k] = ["source", "lens_model"] if np.ndim(v) == 2 else ["source"]


def _attrs(prep: Prepared, seed: int, n_c: int, n_s: int, *, sampler: str, inference_library: str) -> dict:
    return {
        "hilens_version": __version__, "inference_library": inference_library, "sampler": sampler,
        "num_chains": n_c, "num_samples": n_s, "seed": int(seed),
        "prior_kind": prep.prior_kind, "priors": json.dumps([p.describe() for p in prep.priors]),
        "lens_models": json.dumps(prep.lens_models),
        "emulators": json.dumps([[{"source": e.source, "lens_model": e.lens_model, "z_source": e.z_source,
                                   "mhi_range": list(e.mhi_range), "fit_loss": e.fit_info.get("loss"),
                                   "simset_seed": str(e.provenance.get("seed")),
                                   "n_draws": e.provenance.get("n_draws")} for e in emus]
                                 for emus in prep.emulators], default=str),
        "likelihood": "Normal(S0 | mu M_HI / (49.7 D_L^2), sigma_S); upper limits: Phi((S_lim - S_HI)/sigma_S)",
    }


def _flux_input_attr(sources, attrs: dict):
    given = [getattr(s_, "flux_input", None) for s_ in sources]
    if any(given):
        attrs["flux_input"] = json.dumps(given)


def pointwise_log_likelihood(flux_model, flux_obs, sigma, upper, key):
    """Per posterior draw and source, the log-likelihood of the observed flux and one replicated observation.

    ``flux_model``: S_HI per draw (chain, draw, source) [Jy Hz]; ``flux_obs`` S0 (the limit S_lim for an upper
    limit), ``sigma`` sigma_S [Jy Hz], ``upper`` (source,) bool. Returns (log_lik, flux_rep), both (chain, draw,
    source): log_lik = log Normal(S0 | S_HI, sigma_S) [log of 1/(Jy Hz)] for a detection and
    log Phi((S_lim - S_HI) / sigma_S) (a probability) for an upper limit, the likelihood of
    :func:`~.model.hi_mass_model` (METHOD.md "Inference"); flux_rep ~ Normal(S_HI, sigma_S) [Jy Hz], the model's
    replicated measurement (for an upper limit: the flux a measurement would have given, to set against S_lim).
    These are ArviZ's ``log_likelihood`` and ``posterior_predictive`` groups (``az.loo``, ``az.compare``,
    ``az.plot_ppc``; docs/inference-files.md).
    """
    from scipy.special import log_ndtr
    from scipy.stats import norm

    fm = np.asarray(flux_model, dtype=float)
    s0 = np.asarray(flux_obs, dtype=float)
    sg = np.asarray(sigma, dtype=float)
    up = np.asarray(upper, dtype=bool)
    log_lik = np.where(up, log_ndtr((s0 - fm) / sg), norm.logpdf(s0, loc=fm, scale=sg))
    rep = fm + sg * np.asarray(jax.random.normal(key, fm.shape))
    return log_lik, rep


#: the reconstruction engines of :func:`reconstruct_many`
ENGINES = ("auto", "nuts", "quadrature")

_POSTERIOR_VARS = ("log_mhi", "log_mu", "mu_hi", "flux_model", "model_resp", "model_weights")


def _merge_sources(parts: dict, n_src: int, mode: str) -> dict:
    out = {}
    for idx, d in parts.values():
        for k, v in d.items():
            if k == "model_weights" and mode == "joint":
                out[k] = v
                continue
            if k not in out:
                out[k] = np.zeros(v.shape[:2] + (n_src,) + v.shape[3:], dtype=v.dtype)
            out[k][:, :, idx] = v
    return out


def _merge_stats(parts: dict, n_src: int, mode: str, n_c: int, n_s: int) -> dict:
    names = ("lp", "energy", "diverging", "n_steps", "acceptance_rate", "step_size")
    out = {}
    for idx, st in parts.values():
        for name, v in zip(names, st):
            v = np.asarray(v)  # (G, C, N)
            if name == "lp":
                v = -v
            if mode == "independent":
                if name not in out:
                    out[name] = np.zeros((n_c, n_s, n_src), dtype=v.dtype)
                out[name][:, :, idx] = np.moveaxis(v, 0, -1)
            else:
                out[name] = v[0]
    out["tree_depth"] = (np.floor(np.log2(np.maximum(out["n_steps"], 1))) + 1).astype(int)
    return out


def _keep_sources(part: list, sub, keep) -> list:
    """The sources ``keep`` (positions in ``sub``) of one run's part [idx, sites, stats, n_div]."""
    return [sub[keep], {k: v[:, :, keep] for k, v in part[1].items()},
            tuple(np.asarray(v)[keep] for v in part[2]), part[3][keep]]


def _convergence_score(sites: dict, n_div, n_chains: int, rhat_max: float = 1.01, ess_min: float = 400.0):
    """Per source, how far its chains are from the thresholds of :func:`check_convergence` (0: all met):
    divergences + 100 (r_hat - rhat_max)_+ + (1 - ESS / ess_min)_+ over log_mhi and log_mu (bulk and tail ESS)."""
    import arviz as az

    if n_chains < 2:
        return np.asarray(n_div, dtype=float)
    ds = az.convert_to_dataset({k: np.asarray(sites[k]) for k in ("log_mhi", "log_mu")})  # (chain, draw, source)
    rhat = az.rhat(ds)
    eb = az.ess(ds, method="bulk")
    et = az.ess(ds, method="tail")
    out = np.asarray(n_div, dtype=float).copy()
    for v in ("log_mhi", "log_mu"):
        r = np.nan_to_num(np.asarray(rhat[v].values, dtype=float).reshape(-1), nan=np.inf)
        e = np.minimum(np.asarray(eb[v].values, dtype=float), np.asarray(et[v].values, dtype=float)).reshape(-1)
        e = np.nan_to_num(e, nan=0.0)
        out += 100.0 * np.maximum(r - rhat_max, 0.0) + np.maximum(1.0 - e / ess_min, 0.0)
    return out


def _unique(names):
    out = []
    for n in names:
        nm = str(n)
        i = 1
        while nm in out:
            nm = f"{n}#{i}"
            i += 1
        out.append(nm)
    return out


def _constant_data(prep: Prepared) -> dict:
    d = prep.data
    out = {
        "flux_jyhz": np.asarray(d.flux), "sigma_jyhz": np.asarray(d.sigma),
        "upper_limit": np.asarray(d.upper).astype(np.int8), "z_source": prep.z_source,
        "d_l_mpc": prep.d_l, "log10_flux_const": np.asarray(d.log_c), "weights": prep.weights,
        "emulator_mhi_lo": np.asarray(d.emu.lo), "emulator_mhi_hi": np.asarray(d.emu.hi),
    }
    if prep.prior_kind == "loguniform":
        out["prior_lo"] = np.asarray(d.prior_lo)
        out["prior_hi"] = np.asarray(d.prior_hi)
    else:
        for nm in ("log_mstar_im", "err_log_mstar_im", "log_mu_im", "err_log_mu_im"):
            out[f"prior_{nm}"] = np.asarray([float(getattr(p, nm)) for p in prep.priors])
    return out


def _check_posterior_range(idata, prep: Prepared):
    x = np.asarray(idata.posterior["log_mhi"].values)  # (C, N, S)
    lo = np.asarray(prep.data.emu.lo).max(axis=1)
    hi = np.asarray(prep.data.emu.hi).min(axis=1)
    for i, name in enumerate(prep.names):
        xi = x[..., i]
        frac = float(np.mean((xi < lo[i]) | (xi > hi[i])))
        if frac > 0.01:
            msg = (f"source {name}: {100 * frac:.1f} % of the posterior of log10 M_HI lies outside the emulators' "
                   f"common range [{lo[i]:g}, {hi[i]:g}] (furthest {max(lo[i] - xi.min(), xi.max() - hi[i]):.3f} dex "
                   "beyond); extend the simulations")
            warnings.warn(EmulatorWarning(msg), stacklevel=3)
            log.warning(msg)
