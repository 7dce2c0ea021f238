"""Population inference benchmarks (issue 11): ``python benchmarks/population.py bench|sbc|scaling``.

* ``bench``: fit N = 500 sources (analytic Gaussian emulators, 3 lens configurations, S/N 5 at the reference
  relation, 3-sigma limits) and print the time of the tables, NUTS (2 chains x (500 + 1000)) and the per-source
  draws, and the recovery of the hidden relation; target < 2 min on 2 cores.
* ``sbc``: population SBC, 100 populations x 30 sources drawn from the default hyperpriors (1 chain, 300 + 300); coverage (binomial
  z), rank uniformity, bias and width, and the naive route's bias.
* ``scaling``: bias and 68 % width of alpha, beta, sigma versus N (5, 15, 30, 100) and versus the detected
  fraction (S/N 2, 5, 15 at the reference relation).
Run from the repository root (``python benchmarks/population.py sbc``); figures are printed, nothing written.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from hilens_infer import population as P  # noqa: E402
from hilens_infer.population.sbc import population_sbc  # noqa: E402
from hilens_infer.jaxcache import enable as enable_jax_cache  # noqa: E402
enable_jax_cache()  # the persistent compilation cache, as the hilens command has it

EMUS = [[P.gaussian_emulator(m, sd, slope_per_dex=-0.1, z_source=1.0, name=f"g{i}")]
        for i, (m, sd) in enumerate(((0.3, 0.10), (0.8, 0.15), (1.3, 0.25)))]


def bench(n: int = 500, relation=(9.3, 0.8, 0.25)):
    emus = [EMUS[j % 3] for j in range(n)]
    s = P.mock_sample(jax.random.PRNGKey(11), emus, np.full(n, 1.0), relation, snr=5.0, limit_nsigma=3.0)
    for rep in range(2):  # the first run compiles the sampler; the second is what a later fit of that size costs
        t = time.perf_counter()
        idata = P.fit_population(s, num_warmup=500, num_samples=1000, num_chains=2, seed=rep)
        wall = time.perf_counter() - t
        a = idata.posterior.attrs
        print(f"N={n} run {rep}: total {wall:.1f} s (tables {a['tables_s']:.1f}, NUTS {a['nuts_s']:.1f}, "
              f"per-source draws {a['log_mu_s']:.1f}); divergences "
              f"{int(idata.sample_stats['diverging'].values.sum())}")
    j = P.population_json(idata)
    for k, v in zip(("alpha", "beta", "sigma"), relation):
        print(f"  {k}: truth {v:.3f}, median {j[k + '_median']:.3f} [{j[k + '_lo68']:.3f}, {j[k + '_hi68']:.3f}]")


def sbc(n_pop: int = 100, n_src: int = 30):
    t = time.perf_counter()
    # one chain of 300 + 300 per population: what the loaded 2 cores allow
    r = population_sbc(EMUS, n_pop, n_src, seed=0, snr=5.0, limit_nsigma=3.0, num_warmup=300, num_samples=300,
                       num_chains=1, batch=10)
    print(r.table())
    print(f"timings {r.timings}, total {time.perf_counter() - t:.0f} s")
    return r


def scaling():
    for n in (5, 15, 30, 100):
        r = population_sbc(EMUS, 20, n, seed=1, snr=5.0, limit_nsigma=3.0, num_warmup=300, num_samples=300,
                           num_chains=1, batch=10)
        print(f"N={n:3d} det={np.mean(r.detected_fraction):.2f} " + "  ".join(
            f"{k}: bias {r.bias[k]:+.3f} w68 {r.width68[k]:.3f}" for k in ("alpha", "beta", "sigma")) +
              f"  naive bias alpha {np.nanmean(r.naive['alpha'] - r.truth['alpha']):+.3f} beta "
              f"{np.nanmean(r.naive['beta'] - r.truth['beta']):+.3f}")
    for snr in (2.0, 5.0, 15.0):
        r = population_sbc(EMUS, 20, 30, seed=2, snr=snr, limit_nsigma=3.0, num_warmup=300, num_samples=300,
                           num_chains=1, batch=10)
        print(f"S/N={snr:4.1f} det={np.mean(r.detected_fraction):.2f} " + "  ".join(
            f"{k}: bias {r.bias[k]:+.3f} w68 {r.width68[k]:.3f}" for k in ("alpha", "beta", "sigma")) +
              f"  naive bias alpha {np.nanmean(r.naive['alpha'] - r.truth['alpha']):+.3f} beta "
              f"{np.nanmean(r.naive['beta'] - r.truth['beta']):+.3f}")


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "bench"
    {"bench": bench, "sbc": sbc, "scaling": scaling}[what]()
