"""One source behind every lens model of its cluster: :func:`compare_lens_models` and :class:`ModelComparison`.

For each model (a lens-catalogue name, ``best.par[#k]``, an HFF pair, an analytic spec):

1. the source's own images are traced through that model to place the source (``Source.source_offsets``;
   the teams put it arcseconds apart), with the rms scatter of the traced images about their mean;
2. the source is simulated behind it (resumable chunk files when ``out_dir`` is given) over the part of the
   prior the model's field supports (:mod:`hilens_infer.simulate.support`), and an emulator is fitted on 80 %
   of the draws and validated (PIT/quantiles) on the rest;
3. mu_HI at the table masses (:func:`.spread.mu_at_masses`) and the mock detection's posterior with that model
   alone.

Across the models: the spread of the medians and the models outside the others' 68 % band
(:func:`.spread.cross_model_spread`), and the mock's posterior under the mixture p(log mu | log M) =
sum_k w_k p_k(log mu | log M) (METHOD.md "Inference", the model index marginalised) for each weighting of
:mod:`.weights`: equal, inferred (Dirichlet), from the image set, user-given. The spread of the single-model
posteriors is the lens-model systematic; the mixture folds it in.
"""
from __future__ import annotations

import json
import re
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from ..calibration import prepare_emulator
from ..emulator import mu_of_mhi_bands
from ..errors import InputError
from ..infer import LogUniformPrior, parse_prior, quadrature_posteriors, reconstruct, summarize
from ..lens.registry import lens_descriptor_record
from ..simulate import ForwardModel, SimulationConfig, fresh_key, load_lens_cached, realisation_label
from ..sources import check_in_footprint, load_source, trace_to_source_plane
from .spread import TABLE_MASSES, cross_model_spread, mass_key, mu_at_masses
from .weights import normalise_weights

__all__ = ["ModelComparison", "compare_lens_models"]


@dataclass
class ModelComparison:
    """Result of :func:`compare_lens_models`: ``models`` (one record per lens model, see ``to_dict``), the fitted
    ``emulators`` and ``validations`` (same order), ``bands`` (for figures), the ``mock``, ``posteriors`` (single
    models and mixtures), ``across`` (spread, outliers), ``weights`` (per weighting), ``timings`` [s]."""

    source: str
    labels: list
    specs: list
    models: list
    emulators: list
    validations: list
    bands: dict
    mock: dict
    posteriors: dict
    across: dict
    weights: dict
    recon_prior: str
    timings: dict
    figure: Path | None = None
    image_scores: dict | None = None

    def table(self) -> str:
        """Plain-text table: per model, team, source rms, validation and median mu_HI at the table masses; then the
        spread, the outliers and the mock's posteriors."""
        head = (f"  {'model':<26} {'team':<11} {'rms':>6} {'M_max':>5} {'KS p':>6} {'|dq|':>6}  "
                + "  ".join(f"mu@{m:g}".rjust(7) for m in TABLE_MASSES))
        rows = [head]
        for rec, val in zip(self.models, self.validations):
            mu = [rec["mu_median_at"][mass_key(m)] for m in TABLE_MASSES]
            rows.append(f"  {rec['name'][:26]:<26} {str(rec['team'])[:11]:<11} {rec['source_rms_arcsec']:6.2f} "
                        f"{rec['log_mhi_range'][1]:5.2f} {float(np.min(val.ks_pvalue)):6.3f} {val.max_abs_diff:6.4f}  "
                        + "  ".join("      -" if v is None else f"{v:7.2f}" for v in mu))
        sp = self.across["spread"]
        rows.append("  " + "spread max/min".ljust(26 + 1 + 11 + 1 + 6 + 1 + 5 + 1 + 6 + 1 + 6 + 1) + "  ".join(
            f"{sp[mass_key(m)]['ratio_max_min']:7.2f}" if sp[mass_key(m)].get("n_models", 0) > 1 else "      -"
            for m in TABLE_MASSES))
        for m in TABLE_MASSES:
            out = self.across["outliers"][mass_key(m)]
            if out:
                rows.append(f"  outside the others' 68 % band at log M_HI {m:g}: {', '.join(out)}")
        rows.append("")
        rows.append(f"  mock: log M_HI = {self.mock['log_mhi']:.2f} behind {self.mock['lens_label']}, mu_HI = "
                    f"{self.mock['mu']:.2f}, S0 = {self.mock['flux_obs_jyhz']:.1f} +- {self.mock['sigma_jyhz']:.1f} "
                    f"Jy Hz; reconstruction prior {self.recon_prior}")
        for name, p in self.posteriors.items():
            probs = p.get("model_probabilities")
            extra = ("  P(model): " + ", ".join(f"{k} {v:.2f}" for k, v in probs.items())) if probs and len(probs) > 1 \
                else ""
            rows.append(f"  {name[:40]:<40} log M_HI = {p['log_mhi_median']:.3f} (68 %: {p['log_mhi_lo68']:.3f}-"
                        f"{p['log_mhi_hi68']:.3f}){extra}")
        return "\n".join(rows)

    def to_dict(self) -> dict:
        """All numbers as plain Python (``comparison.json``)."""
        return {
            "source": self.source, "labels": self.labels, "specs": self.specs, "models": self.models,
            "table_masses": [mass_key(m) for m in TABLE_MASSES],
            "across_models": self.across, "weights": self.weights, "mock": self.mock,
            "reconstruction_prior": self.recon_prior, "posteriors": self.posteriors,
            "mixture_shift": _mixture_shift(self.posteriors), "image_scores": self.image_scores,
            "timings": self.timings,
            "figure": str(self.figure) if self.figure else None,
        }

    def save(self, out_dir) -> None:
        """Write ``comparison.json`` (:meth:`to_dict`) and ``comparison.txt`` (:meth:`table`) into ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "comparison.json").write_text(json.dumps(self.to_dict(), indent=1, default=float))
        (out / "comparison.txt").write_text(self.table() + "\n")


def _mixture_shift(posteriors: dict) -> dict:
    """How the mixture posterior moves between weightings: median and 68 % width relative to equal weights [dex]."""
    ref = posteriors.get("mixture (equal weights)")
    if ref is None:
        return {}
    w0 = ref["log_mhi_hi68"] - ref["log_mhi_lo68"]
    return {name: {"median_minus_equal_dex": p["log_mhi_median"] - ref["log_mhi_median"],
                   "width68_over_equal": (p["log_mhi_hi68"] - p["log_mhi_lo68"]) / w0 if w0 > 0 else None}
            for name, p in posteriors.items() if name.startswith("mixture")}


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9._#-]+", "-", label.replace("/", "-")).strip("-") or "lens"


def _model_record(label: str, spec: str, lens, src, cfg) -> dict:
    """Name, team, method and the source position through this model (images traced, rms) [arcsec, deg]."""
    rec = lens_descriptor_record(lens) or {}
    out = {"name": label, "spec": spec, "team": rec.get("team"), "method": rec.get("method"),
           "version": rec.get("version"), "reference": rec.get("reference"), "cluster": rec.get("cluster"),
           "z_lens": float(lens.z_lens)}
    rms, n_im = 0.0, 0
    if src.images and cfg.position != "stored":
        # the images traced once: their mean is Source.source_offsets' "auto" position, their scatter the rms
        ra = np.array([im.ra_deg for im in src.images])
        dec = np.array([im.dec_deg for im in src.images])
        t = trace_to_source_plane(lens, ra, dec, src.z, cfg.cosmo, what=f"source {src.name}")
        x, y = (float(v) for v in t.mean(axis=0))
        check_in_footprint(lens, [x], [y], f"source {src.name} (source plane)")
        rms = float(np.sqrt(np.mean(np.sum((t - t.mean(axis=0)) ** 2, axis=1))))
        n_im = int(len(ra))
    else:
        x, y = src.source_offsets(lens, cfg.cosmo, cfg.position)
    ra0, dec0 = lens.frame.to_radec(x, y)
    out.update({"source_x_arcsec": float(x), "source_y_arcsec": float(y), "source_ra_deg": float(ra0),
                "source_dec_deg": float(dec0), "source_rms_arcsec": rms, "n_images_traced": n_im})
    return out


def compare_lens_models(source, lens_specs: Sequence[str], labels: Sequence[str] | None = None, *, n: int = 8000,
                        prior: str = "uniform:8,11", recon_prior: str = "loguniform:8,11", z_lens: float | None = None,
                        out_dir=None, config=None, mock_log_mhi: float = 9.8, mock_model: int = 0,
                        sigma_frac: float = 0.2, seed: int = 0, weights: Sequence[float] | None = None,
                        image_weights: Mapping[str, float] | None = None, image_scores: dict | None = None,
                        inferred: str = "exact", nuts: dict | None = None,
                        progress: Callable | None = None) -> ModelComparison:
    """Simulate ``source`` behind every lens model, fit/validate one emulator each, and compare them (module docstring).

    ``lens_specs``: two or more lens specs; ``labels``: names for tables and figures (default: the descriptor name or
    :func:`hilens_infer.simulate.lens_label`). ``n`` draws per model with the log M_HI ``prior`` (80 % fitted, 20 %
    held out for the validation; on the CATS S1063 gold and A2744 models 6000 fitted draws pass KS p > 0.01 in all 5
    bins and 0.02 dex, 1600 do not). ``recon_prior``: the reconstruction prior (:func:`hilens_infer.infer.parse_prior`);
    a log-uniform one is narrowed to the mass range every model supports (and says so in ``recon_prior``).
    The mock: a fresh ray-traced disk of log10 M_HI = ``mock_log_mhi`` behind model ``mock_model``,
    S0 ~ Normal(S_HI, sigma_S) [Jy Hz] with sigma_S = ``sigma_frac`` S_HI. Its posterior is computed with each model
    alone and with the mixture under equal weights, ``image_weights`` ({label: weight}, e.g.
    :func:`hilens_infer.systematics.weights.weights_from_images`) and user ``weights`` (one per model), by quadrature
    (:func:`hilens_infer.infer.quadrature_posteriors`, exact up to its grid; model probabilities from the
    single-model evidences), and with Dirichlet(1)-inferred weights: ``inferred="exact"`` (default) uses that for one
    source this posterior of M_HI is the equal-weight one and E[w_k | S0] = (1 + P_k) / (K + 1); ``"nuts"`` samples it
    (``nuts`` overrides :func:`infer.reconstruct`'s settings), as a check of the sampler. ``out_dir``: chunk files (resumable)
    and ``emulator_<label>.json`` (:meth:`ModelComparison.save` writes the tables;
    :func:`hilens_infer.workflows.run_systematics` the figure as well).
    """
    import jax

    specs = [str(s).strip() for s in lens_specs]
    if len(specs) < 2:
        raise InputError(f"compare_lens_models needs at least two lens models, got {len(specs)}")
    labels = [str(v) for v in labels] if labels is not None else [realisation_label(s) for s in specs]
    if len(labels) != len(specs):
        raise InputError(f"labels: {len(labels)} given for {len(specs)} lens models")
    if len(set(labels)) != len(labels):
        raise InputError(f"labels must be distinct, got {labels}")
    if not 0 <= int(mock_model) < len(specs):
        raise InputError(f"mock_model must index the lens models (0..{len(specs) - 1}), got {mock_model}")
    if not float(sigma_frac) > 0:
        raise InputError(f"sigma_frac must be > 0, got {sigma_frac}")
    user_w = normalise_weights(weights, labels, "weights") if weights is not None else None
    img_w = None
    if image_weights is not None:
        miss = [lab for lab in labels if lab not in image_weights]
        if miss:
            raise InputError(f"image_weights has no weight for {', '.join(miss)} (it has {', '.join(image_weights)})")
        img_w = normalise_weights([image_weights[lab] for lab in labels], labels, "image_weights")
    src = load_source(source)
    say = progress or (lambda m: None)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    cfg = config or SimulationConfig(n=int(n), prior=prior, chunk=min(int(n), 1000), seed=int(seed))
    emus, vals, bands, timings, models = [], [], {}, {}, []
    for spec, lab in zip(specs, labels):
        t0 = time.perf_counter()
        lens = load_lens_cached(spec, z_lens, None)
        rec = _model_record(lab, spec, lens, src, cfg)
        say(f"[systematics] {src.name} behind {lab}: source at ({rec['source_x_arcsec']:.2f}, "
            f"{rec['source_y_arcsec']:.2f}) arcsec, images traced to rms {rec['source_rms_arcsec']:.2f} arcsec; "
            f"simulating {cfg.n} draws ...")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            r = prepare_emulator(src, spec, z_lens=z_lens, config=cfg,
                                 out_dir=(out / "simulations" / _slug(lab)) if out is not None else None)
        for w in caught:
            say(f"[systematics] {lab}: {w.message}")
        emu, val = r["emulator"], r["validation"]
        emus.append(emu)
        vals.append(val)
        lo, hi = (float(v) for v in emu.mhi_range)
        bands[lab] = mu_of_mhi_bands(emu, np.linspace(lo, hi, 61))
        timings[lab] = {"total_s": round(time.perf_counter() - t0, 2),
                        **{k: round(float(v), 2) for k, v in r["timings"].items()}}
        rec.update({"log_mhi_range": [lo, hi], "log_mhi_requested": list(cfg.mass_prior(src).support()),
                    "field_limited": bool(hi < cfg.mass_prior(src).support()[1] - 1e-9),
                    **mu_at_masses(emu),
                    "validation": {"ks_pvalue": [float(v) for v in val.ks_pvalue],
                                   "max_abs_diff_dex": float(val.max_abs_diff), "passed": bool(val.passed())},
                    "timings_s": timings[lab]})
        models.append(rec)
        say(f"[systematics] {lab}: emulator over log M_HI [{lo:.2f}, {hi:.2f}], PIT KS p min "
            f"{float(np.min(val.ks_pvalue)):.3f}, max |dq| {val.max_abs_diff:.4f} dex ({timings[lab]['total_s']:.1f} s)")
        if out is not None:
            emu.save(out / f"emulator_{_slug(lab)}.json")
        if len(models) - 1 == int(mock_model):
            # the mock: a fresh disk through the chosen model, drawn while that model's grids are still cached
            if not emu.mhi_range[0] <= float(mock_log_mhi) <= emu.mhi_range[1]:
                raise InputError(f"mock_log_mhi = {mock_log_mhi} lies outside the mass range {lab} supports "
                                 f"[{emu.mhi_range[0]:.2f}, {emu.mhi_range[1]:.2f}]")
            fm = ForwardModel(src, spec, cfg, z_lens=z_lens)
            mock_draw = fm.draw(fresh_key(int(seed), 7), np.array([float(mock_log_mhi)]))
    across = cross_model_spread(dict(zip(labels, emus)))
    # where the teams put the source: separations on the sky from the first model's position [arcsec]
    import astropy.units as u
    from astropy.coordinates import SkyCoord

    first = SkyCoord(models[0]["source_ra_deg"] * u.deg, models[0]["source_dec_deg"] * u.deg)
    for rec in models:
        here = SkyCoord(rec["source_ra_deg"] * u.deg, rec["source_dec_deg"] * u.deg)
        rec["source_offset_from_first_arcsec"] = float(first.separation(here).arcsec)
    across["source_offset_max_arcsec"] = max(r["source_offset_from_first_arcsec"] for r in models)

    # the reconstruction prior: a log-uniform range ends where the narrowest emulator does
    pr = parse_prior(recon_prior)
    top = min(float(e.mhi_range[1]) for e in emus)
    bottom = max(float(e.mhi_range[0]) for e in emus)
    if isinstance(pr, LogUniformPrior) and (pr.hi > top + 1e-9 or pr.lo < bottom - 1e-9):
        pr = LogUniformPrior(max(pr.lo, bottom), min(pr.hi, top))
        say(f"[systematics] reconstruction prior narrowed to the mass range every model supports: "
            f"loguniform:{pr.lo:g},{pr.hi:g}")
    recon_desc = pr.describe() if hasattr(pr, "describe") else str(pr)
    if not bottom <= float(mock_log_mhi) <= top:
        raise InputError(f"mock_log_mhi = {mock_log_mhi} lies outside the mass range every model supports "
                         f"[{bottom:.2f}, {top:.2f}]")

    d = mock_draw
    s_true = float(d["flux_jyhz"][0])
    sigma = float(sigma_frac) * s_true
    s_obs = s_true + sigma * float(jax.random.normal(jax.random.fold_in(fresh_key(int(seed), 8), 0), ()))
    mock = {"log_mhi": float(mock_log_mhi), "lens_label": labels[int(mock_model)], "mu": float(d["mu"][0]),
            "flux_true_jyhz": s_true, "flux_obs_jyhz": s_obs, "sigma_jyhz": sigma,
            "inc_deg": float(d["inc_deg"][0]), "pa_deg": float(d["pa_deg"][0]), "r_c": float(d["r_c"][0])}
    kw = {"num_chains": 4, "num_warmup": 500, "num_samples": 1000, "seed": int(seed), **(nuts or {})}
    eq = [1.0 / len(emus)] * len(emus)
    weightings = {"equal": eq}
    if img_w is not None:
        weightings["images"] = img_w
    if user_w is not None:
        weightings["user"] = user_w
    posts = {}
    t0 = time.perf_counter()
    # every fixed-weight posterior by quadrature (exact up to its grid: infer.quadrature_posteriors), the
    # model probabilities from the single-model evidences: P(k | S0) = w_k Z_k / sum_j w_j Z_j
    log_z = []
    for lab, e in zip(labels, emus):
        q = quadrature_posteriors([e], s_obs, sigma, pr, z_source=src.z, cosmology=cfg.cosmo)
        log_z.append(float(q.log_evidence[0]))
        posts[f"{lab} alone"] = {**q.summary()[0], "engine": "quadrature", "model_probabilities": {}}
    log_z = np.asarray(log_z)
    names = {"equal": "mixture (equal weights)", "images": "mixture (image-set weights)",
             "user": "mixture (user weights)"}
    for key, w in weightings.items():
        q = quadrature_posteriors(emus, s_obs, sigma, pr, weights=w, z_source=src.z, cosmology=cfg.cosmo)
        lw = np.log(np.maximum(np.asarray(w), 1e-300)) + log_z
        pk = np.exp(lw - lw.max())
        pk /= pk.sum()
        posts[names[key]] = {**q.summary()[0], "engine": "quadrature", "weights": dict(zip(labels, map(float, w))),
                             "model_probabilities": {lab: float(v) for lab, v in zip(labels, pk)}}
    # inferred weights, Dirichlet(1) prior: for one source the likelihood is linear in w, so the posterior of M_HI is
    # the equal-weight one, P(k | S0) is the equal-weight model probability P_k and E[w_k | S0] = (1 + P_k) / (K + 1)
    # (E_Dir[w_j w_k] = (1 + delta_jk) / (K (K + 1))); "nuts" samples it as infer.reconstruct(infer_weights=True) does
    p_eq = posts["mixture (equal weights)"]
    expected = {lab: (1.0 + p_eq["model_probabilities"][lab]) / (len(emus) + 1.0) for lab in labels}
    if inferred == "exact":
        keep = {k: v for k, v in p_eq.items() if k not in ("weights", "engine")}
        keep.update({"engine": "exact (one source: the equal-weight posterior, Dirichlet(1) weight means)",
                     "weights_posterior_mean": expected, "weights_posterior_mean_expected": expected})
    elif inferred == "nuts":
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            idata = reconstruct(emus, s_obs, sigma, pr, infer_weights=True, **kw)
        s = summarize(idata)[0]
        keep = {k: s[k] for k in ("log_mhi_median", "log_mhi_lo68", "log_mhi_hi68", "log_mhi_lo95", "log_mhi_hi95",
                                  "mu_median", "r_hat", "ess_bulk", "n_divergent") if k in s}
        keep["engine"] = "nuts"
        keep["model_probabilities"] = {lab: float(v) for lab, v in zip(labels, s.get("model_probabilities", {}).values())}
        if "model_weights" in idata.posterior:
            wpost = np.asarray(idata.posterior["model_weights"].values).reshape(-1, len(emus))
            keep["weights_posterior_mean"] = {lab: float(v) for lab, v in zip(labels, wpost.mean(axis=0))}
        keep["weights_posterior_mean_expected"] = expected
        keep["warnings"] = sorted({" ".join(str(w.message).split())[:300] for w in caught})
    else:
        raise InputError(f"inferred must be 'exact' or 'nuts', got {inferred!r}")
    posts["mixture (inferred weights)"] = keep
    for name, p in posts.items():
        say(f"[systematics] posterior with {name}: log M_HI = {p['log_mhi_median']:.3f}")
    timings["reconstructions_s"] = round(time.perf_counter() - t0, 2)
    for rec in models:
        rec["mock_posterior"] = posts[f"{rec['name']} alone"]
    res = ModelComparison(src.name, labels, specs, models, emus, vals, bands, mock, posts, across,
                          {k: dict(zip(labels, v)) for k, v in weightings.items()}, recon_desc, timings,
                          image_scores=image_scores)
    return res
