"""NUTS runners and lanes: the model for a configuration key, compiled NUTS and prior-predictive runners
(lru_cache'd per configuration, each defined only here), running (group, chain) lanes in blocks over the local
XLA devices, starting points in unconstrained space, and reshaping draws to the source axis.
"""
from __future__ import annotations

from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np

from ..emulator import mixture_components, mixture_quantile
from ..jaxcache import run_stored, stored_kernel
from .model import FluxTables, hi_mass_model, hi_mass_model_flux
from .stack import Prepared, subset


def _make_model(param: str, prior_kind: str, infer_weights: bool, knots: tuple, degree: int, alpha: float,
                quantile_iter: int, has_upper: bool = True, predictive: bool = False):
    kn = np.asarray(knots)
    if param == "flux":
        base = partial(hi_mass_model_flux, prior_kind=prior_kind, infer_weights=infer_weights, knots=kn,
                       degree=degree, dirichlet_alpha=alpha, has_upper=has_upper)
        return lambda args: base(*args)
    base = partial(hi_mass_model, prior_kind=prior_kind, infer_weights=infer_weights, knots=kn, degree=degree,
                   dirichlet_alpha=alpha, quantile_iter=quantile_iter, predictive=predictive, has_upper=has_upper)
    return lambda args: base(args[0])


@lru_cache(maxsize=32)
def _nuts_runner(model_key: tuple, num_warmup: int, num_samples: int, target_accept_prob: float,
                 max_tree_depth: int, dense: bool, n_devices: int = 1):
    """jit(vmap over groups of vmap over chains) of NUTS (Hoffman & Gelman 2014, Alg. 6; NumPyro's iterative
    tree building), each chain with its own dual-averaging step size and mass matrix (Stan's windowed warmup)."""
    from numpyro.infer.hmc import hmc
    from numpyro.infer.util import constrain_fn, potential_energy

    model = _make_model(*model_key)

    def pe_gen(args):
        return partial(potential_energy, model, (args,), {})

    init_kernel, sample_kernel = hmc(potential_fn_gen=pe_gen, algo="NUTS")

    def one_chain(k, z0, args):
        st = init_kernel(z0, num_warmup, dense_mass=dense, target_accept_prob=target_accept_prob,
                         max_tree_depth=max_tree_depth, model_args=(args,), rng_key=k)

        # warmup and sampling in one scan (the kernel adapts while its step counter is below num_warmup): the
        # NUTS step is traced, lowered and compiled once instead of twice; the warmup steps' outputs are dropped
        def step(st, _):
            st = sample_kernel(st, model_args=(args,))
            return st, (st.z, st.potential_energy, st.energy, st.diverging, st.num_steps, st.accept_prob,
                        st.adapt_state.step_size)

        _, tr = jax.lax.scan(step, st, None, length=num_warmup + num_samples)
        tr = jax.tree_util.tree_map(lambda a: a[num_warmup:], tr)
        z_tr = tr[0]
        sites = jax.vmap(lambda zz: constrain_fn(model, (args,), {}, zz, return_deterministic=True))(z_tr)
        return sites, tr[1:]

    # One flat vmap over a block of (group, chain) lanes (compiles about twice as fast as nested vmaps);
    # blocks run one after another (lax.map): vmapped NUTS steps all lanes until the longest tree of the
    # block is built, so small blocks waste fewer gradient evaluations than one block of all lanes.
    block = jax.vmap(one_chain)

    def blocks(k, z, a):
        return jax.lax.map(lambda t: block(*t), (k, z, a))

    return jax.jit(blocks) if n_devices == 1 else jax.pmap(blocks)


def run_lanes(runner_args: tuple, keys, init, gargs, block_lanes: int):
    """Run NUTS on the (G, C) lanes in blocks of ``block_lanes`` (split over the local XLA devices when
    there are several, e.g. after ``numpyro.set_host_device_count``); outputs reshaped to (G, C, ...)."""
    g, c = keys.shape[:2]
    n = g * c
    b = max(1, min(int(block_lanes), n))
    nb = -(-n // b)
    n_dev = min(jax.local_device_count(), nb)
    nb = -(-nb // n_dev) * n_dev
    pad = nb * b - n
    lead = (n_dev, nb // n_dev, b) if n_dev > 1 else (nb, b)

    def prep(a, repeat=None):
        # (G, C, ...) lane arrays are flattened; per-group arrays (G, ...) are repeated once per chain (also for
        # one chain: a (G, ...) array must not be reshaped as if it had a chain axis). NumPy: copies of the values,
        # where eager JAX ops would compile a kernel per shape
        a = np.asarray(a)
        a = np.repeat(a, repeat, axis=0) if repeat is not None else a.reshape((n,) + a.shape[2:])
        if pad:
            a = np.concatenate([a, np.repeat(a[-1:], pad, axis=0)], axis=0)
        return a.reshape(lead + a.shape[1:])

    call = (prep(keys), jax.tree_util.tree_map(prep, init), jax.tree_util.tree_map(lambda a: prep(a, repeat=c), gargs))
    runner = _nuts_runner(*runner_args, n_devices=n_dev)
    if n_dev == 1:
        # the compiled NUTS program kept on disk (jaxcache.stored_kernel): a later process of the same shapes loads
        # it instead of tracing (~5 s), lowering and compiling it again; keyed by the configuration (model key,
        # warmup and draw counts, target acceptance, tree depth, mass matrix) and numpyro's version (its code is
        # traced into the program). Not test-run on load: one run is a whole NUTS run.
        out = run_stored("nuts", runner, *call, key=runner_key(runner_args))
    else:
        out = runner(*call)
    nl = len(lead)
    return jax.tree_util.tree_map(lambda a: np.asarray(a).reshape((nb * b,) + a.shape[nl:])[:n].reshape(
        (g, c) + a.shape[nl:]), out)


def runner_key(args) -> dict:
    """What a compiled runner depends on besides its arguments' shapes (``jaxcache.stored_kernel``'s ``key``): the
    runner's configuration tuple and numpyro's version."""
    import numpyro

    return {"config": repr(args), "numpyro": numpyro.__version__}


def run_prior(model_key: tuple, n: int, keys, gargs):
    """``n`` prior-predictive draws per group (:func:`prior_runner`) from its stored executable
    (``jaxcache.stored_kernel``; test-run on load, a run takes milliseconds)."""
    fn = stored_kernel("prior", prior_runner(model_key, n), keys, gargs, key=runner_key((model_key, n)))
    return fn(keys, gargs)


@lru_cache(maxsize=16)
def prior_runner(model_key: tuple, n: int):
    """jit(vmap) of ``n`` prior-predictive draws of the model of configuration ``model_key`` (the arguments of
    :func:`_make_model`), one PRNG key and argument tuple per group."""
    from numpyro.infer import Predictive

    model = _make_model(*model_key)

    def one(k, args):
        return Predictive(model, num_samples=n)(k, args)

    return jax.jit(jax.vmap(one))


def init_unconstrained(param: str, prep: Prepared, idx, key, n_chains: int, mode: str, infer_weights: bool,
                        tables: FluxTables | None = None):
    """Starting points (G, C, S_g) in the bulk of the posterior, jittered per chain, in unconstrained space."""
    d = subset(prep.data, idx)
    n_src = len(idx)
    k1, k2 = jax.random.split(key)
    jz = 0.3 * np.asarray(jax.random.normal(k2, (n_chains, n_src)))
    if param == "flux":
        tab = subset(tables, idx)
        eg = np.asarray(tab.e_grid)
        sflux = np.asarray(tab.s_ref)[:, None] * 10.0 ** eg
        f, sg = np.asarray(d.flux)[:, None], np.asarray(d.sigma)[:, None]
        from scipy.special import log_ndtr as _lndtr
        log_l = np.where(np.asarray(d.upper)[:, None], _lndtr((f - sflux) / sg), -0.5 * ((f - sflux) / sg) ** 2)
        lp = np.asarray(tab.log_z) + log_l
        wgt = np.exp(lp - lp.max(axis=1, keepdims=True))
        wgt /= wgt.sum(axis=1, keepdims=True)
        mean = (wgt * eg).sum(axis=1)
        sd = np.sqrt(np.maximum((wgt * (eg - mean[:, None]) ** 2).sum(axis=1), 1e-12))
        sd = np.maximum(sd, (eg[:, 1] - eg[:, 0]))
        e0 = mean[None] + 0.3 * sd[None] * np.asarray(jax.random.normal(k1, (n_chains, n_src)))
        e0 = np.clip(e0, eg[:, 0] + 0.5 * (eg[:, 1] - eg[:, 0]), eg[:, -1] - 0.5 * (eg[:, 1] - eg[:, 0]))
        s_fl, s_ce = np.asarray(tab.s_floor)[None], np.asarray(tab.s_ceil)[None]
        frac = np.clip((np.asarray(tab.s_ref)[None] * 10.0 ** e0 - s_fl) / (s_ce - s_fl), 1e-6, 1 - 1e-6)
        kappa = (s_ce - s_fl) / (4.0 * np.asarray(d.sigma)[None])
        v0 = kappa * (np.log(frac) - np.log1p(-frac))  # inverse of the sigmoid map
        init = {"flux_latent": v0, "z_mu": jz}
    else:
        priors = [prep.priors[i] for i in idx]
        x0 = np.array([p.median() for p in priors], dtype=float)
        lo = np.array([p.support()[0] for p in priors])
        hi = np.array([p.support()[1] for p in priors])
        for _ in range(2):  # rough ridge point for detections (log M = log S0 + log c - median log mu)
            lw, m, s = mixture_components(d.emu, jnp.asarray(x0)[:, None], prep.knots, prep.degree)
            lw_tot = (d.log_weights[:, :, None] + lw).reshape(n_src, -1)
            med = np.asarray(mixture_quantile(lw_tot, m.reshape(n_src, -1), s.reshape(n_src, -1), jnp.zeros(n_src)))
            flux = np.asarray(d.flux)
            det = (~np.asarray(d.upper)) & (flux > 2 * np.asarray(d.sigma))
            x0 = np.where(det, np.log10(np.where(det, flux, 1.0)) + np.asarray(d.log_c) - med, x0)
        span = hi - lo
        x0 = np.clip(x0, lo + 0.05 * span, hi - 0.05 * span)
        xs = np.clip(x0[None] + 0.05 * np.asarray(jax.random.normal(k1, (n_chains, n_src))),
                     lo + 0.02 * span, hi - 0.02 * span)
        if prep.prior_kind == "loguniform":
            f = (xs - lo) / (hi - lo)
            xs = np.log(f) - np.log1p(-f)  # inverse of numpyro's sigmoid transform for Uniform
        init = {"log_mhi": xs, "z_mu": jz}
    if mode == "independent":
        init = {k: np.moveaxis(v, 1, 0)[..., None] for k, v in init.items()}  # (S, C, 1)
    else:
        init = {k: v[None] for k, v in init.items()}  # (1, C, S)
    if infer_weights:
        g, c = next(iter(init.values())).shape[:2]
        init["model_weights"] = np.zeros((g, c, prep.weights.shape[1] - 1))  # stick-breaking origin = equal
    return {k: jnp.asarray(v) for k, v in init.items()}


def to_source_axis(samples: dict, mode: str) -> dict:
    """(G, C, N, S_g, ...) -> (C, N, S, ...); shared weights (1, C, N, J) -> (C, N, J)."""
    out = {}
    for k, v in samples.items():
        v = np.asarray(v)
        if k == "model_weights":
            out[k] = np.moveaxis(v, 0, 2) if mode == "independent" else v[0]
        elif mode == "independent":
            out[k] = np.moveaxis(v[:, :, :, 0], 0, 2)
        else:
            out[k] = v[0]
    return out
