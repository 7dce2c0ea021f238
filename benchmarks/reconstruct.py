"""Benchmark of the HI-mass reconstruction (``hilens_infer.infer``) against the grid method.

Prints, for synthetic SimulationSets (``hilens_infer.simset.synthetic_simset``) of 5 lens models:

* one source, 5-model mixture, NUTS 4 chains x 1000 draws (1000 warmup): compile + first run,
  and the run after compilation (target < 5 s);
* 100 sources batched (each with its own 5 emulators), same settings (target < 60 s);
* the direct grid method (``grid_posterior``) on the raw draws for the same problems, and the
  ratio NUTS / grid measured in the same run.

Usage: ``.venv/bin/python benchmarks/reconstruct.py [--draws 20000] [--sources 100] [--host-devices 1]``
(``--host-devices 2`` splits the chains over 2 XLA CPU devices; it must be set before JAX starts).
"""
from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=20000, help="draws per synthetic SimulationSet")
    ap.add_argument("--sources", type=int, default=100, help="sources in the batch")
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=1000)
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--host-devices", type=int, default=1, help="XLA CPU devices (numpyro.set_host_device_count)")
    args = ap.parse_args(argv)
    if args.host_devices > 1:
        import numpyro
        numpyro.set_host_device_count(args.host_devices)

    import dataclasses
    import warnings

    import jax
    import numpy as np

    import hilens_infer  # noqa: F401  (x64)
    from hilens_infer import infer
    from hilens_infer.cosmology import default_cosmology
    from hilens_infer.emulator import fit_emulator
    from hilens_infer.simset import SyntheticMuModel, synthetic_simset
    from hilens_infer.jaxcache import enable as enable_jax_cache
    enable_jax_cache()  # the persistent compilation cache, as the hilens command has it

    print(f"jax {jax.__version__}, devices {jax.devices()}, cpu count {os.cpu_count()}")
    models = [SyntheticMuModel(base=0.45), SyntheticMuModel(base=0.35, slope=-0.08, amp2=0.15),
              SyntheticMuModel(base=0.55, slope=-0.15, amp2=0.4), SyntheticMuModel(base=0.30, amp2=0.0),
              SyntheticMuModel(base=0.50, width0=0.14, alpha=2.0)]
    t0 = time.perf_counter()
    sims = [synthetic_simset(jax.random.PRNGKey(10 + k), args.draws, (8.0, 11.0), m, source="bench",
                             lens_model=f"team{k}", z_source=0.5, seed=10 + k) for k, m in enumerate(models)]
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    emus = [fit_emulator(s) for s in sims]
    t_fit = time.perf_counter() - t0
    print(f"synthetic draws: {t_sim:.1f} s; 5 emulator fits ({args.draws} draws each): {t_fit:.1f} s")

    prior = infer.LogUniformPrior(8.2, 10.8)
    s_true = float(default_cosmology().hi_flux_jyhz(9.3, 10 ** 0.5, 0.5))
    sigma = s_true / 8.0
    kw = dict(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples, check=False)

    # ---- one source --------------------------------------------------------------------------
    t0 = time.perf_counter()
    infer.reconstruct(emus, s_true, sigma, prior, seed=0, **kw)
    t_first = time.perf_counter() - t0
    times = []
    for seed in (1, 2, 3):
        t0 = time.perf_counter()
        idata = infer.reconstruct(emus, s_true, sigma, prior, seed=seed, **kw)
        times.append(time.perf_counter() - t0)
    t_one = min(times)
    summ = infer.summarize(idata)[0]
    t0 = time.perf_counter()
    grid = infer.grid_posterior(sims, s_true, sigma, prior)
    t_grid1 = time.perf_counter() - t0
    print("\n== one source, 5 lens models, %d chains x %d draws (+%d warmup)" % (args.chains, args.samples,
                                                                               args.warmup))
    print(f"  compile + first run      : {t_first:8.2f} s")
    print(f"  run after compilation    : {t_one:8.2f} s   (best of 3; target < 5 s)  "
          f"{'OK' if t_one < 5 else 'SLOW'}")
    print(f"  grid method (raw draws)  : {t_grid1:8.2f} s   ratio NUTS/grid = {t_one / t_grid1:.2f}")
    print(f"  NUTS: median log M_HI {summ['log_mhi_median']:.3f}, 68% [{summ['log_mhi_lo68']:.3f}, "
          f"{summ['log_mhi_hi68']:.3f}], r_hat {summ['r_hat']:.4f}, ESS {summ['ess_bulk']:.0f}, "
          f"divergences {summ['n_divergent']}")
    g = grid.summary()
    print(f"  grid: median log M_HI {g['log_mhi_median']:.3f}, 68% [{g['log_mhi_lo68']:.3f}, {g['log_mhi_hi68']:.3f}]")

    # ---- many sources ------------------------------------------------------------------------
    n = int(args.sources)
    rng = np.random.default_rng(5)
    true_m = rng.uniform(8.6, 10.4, n)
    sources = []
    for i in range(n):
        name = f"bench{i:03d}"
        e_i = [dataclasses.replace(e, provenance={**e.provenance, "source": name}) for e in emus]
        s_i = float(default_cosmology().hi_flux_jyhz(true_m[i], 10 ** 0.5, 0.5))
        sig_i = s_i / rng.uniform(4.0, 15.0)
        sources.append(infer.SourceInput(e_i, s_i + sig_i * rng.normal(), sig_i, prior, name=name))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        infer.reconstruct_many(sources, seed=0, **kw)
    t_first_b = time.perf_counter() - t0
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idb = infer.reconstruct_many(sources, seed=1, **kw)
    t_batch = time.perf_counter() - t0
    sb = infer.summarize(idb)
    n_bad = sum((s["r_hat"] > 1.01) or (s["ess_bulk"] < 400) or (s["n_divergent"] > 0) for s in sb)
    t0 = time.perf_counter()
    n_grid = min(n, 10)
    for src in sources[:n_grid]:
        infer.grid_posterior(sims, float(src.flux_jyhz), float(src.sigma_jyhz), prior)
    t_grid_b = (time.perf_counter() - t0) * n / n_grid
    print(f"\n== {n} sources batched, 5 lens models each, {args.chains} chains x {args.samples} draws")
    print(f"  compile + first run      : {t_first_b:8.2f} s")
    print(f"  run after compilation    : {t_batch:8.2f} s   (target < 60 s)  {'OK' if t_batch < 60 else 'SLOW'}")
    print(f"  per source               : {t_batch / n:8.3f} s")
    print(f"  grid method, {n} sources : {t_grid_b:8.2f} s   (extrapolated from {n_grid})   "
          f"ratio NUTS/grid = {t_batch / t_grid_b:.2f}")
    print(f"  sources failing r_hat<=1.01 / ESS>=400 / 0 divergences: {n_bad} of {n}")
    print(f"  mean steps per NUTS iteration: {float(idb.sample_stats['n_steps'].mean()):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
