"""The population commands as one call each: :func:`fit_population_file` (``hilens population fit``) and
:func:`forecast_to_dir` (``hilens population forecast``)."""
from __future__ import annotations

import json
from pathlib import Path
from ..calibration.util import to_jsonable
from ..infer.summary import save_posterior
from ..outputs import write_text_atomic
from ..plots import plot_forecast, plot_population_corner, plot_relation, save_figure
from ..population import fit_population, parse_hyperpriors, population_json, read_population_table
from ..population.forecast import forecast

__all__ = ["fit_population_file", "forecast_to_dir"]


def fit_population_file(table, out_path, *, hyperpriors: str | None = None, plots_dir=None, fit_gamma: bool = False,
                        num_warmup: int = 1000, num_samples: int = 1000, num_chains: int = 2, seed: int = 0,
                        parametrisation: str = "marginal") -> dict:
    """Fit the M*-M_HI relation to the population table ``table`` (:func:`hilens_infer.population.fit_population`
    with the hyperpriors of the spec ``hyperpriors``, :func:`~hilens_infer.population.parse_hyperpriors`) and write
    the posterior (netCDF) to ``out_path``; ``plots_dir``: ``corner.png`` and ``relation.png`` in it. Returns the
    summary (:func:`hilens_infer.population.population_json`: medians and 68/95 % intervals of alpha, beta, sigma
    [dex] and gamma, the number of sources and of divergent transitions)."""
    sample = read_population_table(table)
    hyper = parse_hyperpriors(hyperpriors)
    idata = fit_population(sample, hyper, fit_gamma=fit_gamma, num_warmup=num_warmup, num_samples=num_samples,
                           num_chains=num_chains, seed=seed, parametrisation=parametrisation)
    save_posterior(idata, out_path)
    if plots_dir:
        for name, fig in (("corner.png", plot_population_corner(idata)), ("relation.png", plot_relation(idata))):
            save_figure(fig, Path(plots_dir) / name, dpi=110)
    return population_json(idata)


def forecast_to_dir(targets, hours, out_dir, *, target_counts=None, relation=None, band: str = "uhf",
                    n_repeats: int = 4, limit_nsigma: float | None = 3.0, seed: int = 0) -> dict:
    """Expected 68 % widths of alpha, beta, sigma versus total ``hours`` and numbers of targets
    (:func:`hilens_infer.population.forecast.forecast` on the target list ``targets``, a population table whose
    fluxes are ignored), written as ``forecast.json`` and ``forecast.png`` into ``out_dir``. Returns the forecast."""
    t = read_population_table(targets)
    r = forecast(t, hours, target_counts=target_counts, relation=relation, band=band, n_repeats=n_repeats,
                 limit_nsigma=limit_nsigma, seed=seed)
    out = Path(out_dir)
    write_text_atomic(out / "forecast.json", json.dumps(to_jsonable(r), indent=1))
    fig = plot_forecast(r)
    save_figure(fig, out / "forecast.png", dpi=110)
    return r
