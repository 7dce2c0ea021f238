"""``hilens reconstruct`` as one call: :func:`reconstruct_to_file`, the analyst's one command.

From emulator files, or from a source and its lens models (``@CLUSTER``: every model of the cluster), whose
ensembles and emulators are simulated and fitted where missing and reused where present
(:func:`hilens_infer.calibration.prepare.emulators_for`), to the posterior of the intrinsic HI mass
(:func:`hilens_infer.infer.reconstruct`: exact quadrature draws for fixed weights, NUTS for inferred ones) written
as netCDF, with its summary.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Callable, Sequence

from ..emulator import load_emulator
from ..errors import InputError
from ..infer import parse_prior, reconstruct, save_posterior, summarize

__all__ = ["reconstruct_to_file"]

#: the entries of the summary that :func:`reconstruct_to_file` returns, in order
SUMMARY_KEYS = ("log_mhi_median", "log_mhi_lo68", "log_mhi_hi68", "log_mhi_lo95", "log_mhi_hi95", "mu_median",
                "model_probabilities")


def reconstruct_to_file(flux, sigma, prior: str, out_path, *, emulators: Sequence | None = None, source=None,
                        lens_specs: Sequence[str] | None = None, sim_draws: int = 2000, sim_dir=None,
                        weights: Sequence[float] | None = None, infer_weights: bool = False,
                        upper_limit: bool = False, velocity_convention: str = "rest", num_chains: int = 4,
                        num_warmup: int = 1000, num_samples: int = 1000, seed: int = 0,
                        target_accept_prob: float = 0.85, engine: str = "auto", corner=None,
                        progress: Callable | None = None) -> tuple[dict, list]:
    """The posterior of log10 M_HI [log10 Msun] of a lensed flux ``flux`` +- ``sigma`` (Jy Hz, or astropy
    quantities converted at the emulators' z_source in ``velocity_convention``) under ``prior``
    (:func:`hilens_infer.infer.parse_prior`), written to the netCDF file ``out_path``.

    The lens models: ``emulators`` (JSON files, one per model), or ``source`` with ``lens_specs``: ``sim_draws``
    simulated draws per model with log M_HI uniform over the prior's support within [6, 12], kept in ``sim_dir``
    (default ``reconstruct_emulators/`` beside ``out_path``) and reused by later calls with the same inputs.
    ``weights``: lens-model weights (default equal); ``infer_weights``: Dirichlet(1) weights; ``upper_limit``: the
    observation is S0 < ``flux``; ``engine`` and the sampler settings as :func:`hilens_infer.infer.reconstruct_many`; ``corner``: a PNG path
    for the corner plot; ``progress``: callable(str) for the simulation and fit steps.

    Returns (summary, warnings): the summary has :data:`SUMMARY_KEYS`, mu_HI's 68 % interval, r_hat, bulk ESS,
    divergences, the engine that made the posterior (``"quadrature"`` or ``"nuts"``), the posterior's path, the emulators' paths (when built) and the corner plot's path (when drawn);
    the warnings (``warnings.WarningMessage``) are those of the sampler (convergence), the posterior being written
    all the same.
    """
    pr = parse_prior(prior)
    built = None
    if emulators and (source or lens_specs):
        raise InputError("give either --emulators or --source with --lens, not both")
    if emulators:
        emus = [load_emulator(p) for p in emulators]
    elif source and lens_specs:
        # imported in this branch only: the simulation layers cost ~1 s of start-up that emulator files do not need
        from ..calibration.prepare import emulators_for
        from ..simulate.priors import LOG_MHI_LIMITS

        lo, hi = pr.support()
        lo, hi = max(lo, LOG_MHI_LIMITS[0]), min(hi, LOG_MHI_LIMITS[1])
        sim_dir = sim_dir or (Path(out_path).parent / "reconstruct_emulators")
        built = emulators_for(source, lens_specs, sim_dir, n=sim_draws, prior=f"uniform:{lo:.4g},{hi:.4g}",
                              seed=seed, progress=progress)
        emus = [e for _, e, _ in built]
    else:
        raise InputError("--emulators EMU... or --source SRC with --lens MODEL... (@CLUSTER for every model of a "
                         "cluster) is required")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        idata = reconstruct(emus, flux, sigma, pr, upper_limit=upper_limit, weights=weights,
                            velocity_convention=velocity_convention, infer_weights=infer_weights,
                            num_chains=num_chains, num_warmup=num_warmup, num_samples=num_samples, seed=seed,
                            target_accept_prob=target_accept_prob, engine=engine)
    save_posterior(idata, out_path)
    s = summarize(idata)[0]
    out = {k: s[k] for k in SUMMARY_KEYS}
    out.update({"mu_lo68": s["mu_lo68"], "mu_hi68": s["mu_hi68"], "r_hat": s["r_hat"], "ess_bulk": s["ess_bulk"],
                "n_divergent": s["n_divergent"], "engine": str(idata.posterior.attrs.get("engine", "nuts")),
                "posterior": str(out_path)})
    if built is not None:
        out["emulators"] = [str(p) for _, _, p in built]
    if corner:
        from ..plots import plot_corner, save_figure

        fig = plot_corner(idata)
        save_figure(fig, corner, dpi=100)
        out["corner"] = str(corner)
    return out, list(caught)
