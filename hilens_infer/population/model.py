"""The hierarchical HI-stellar mass model (NumPyro): :class:`Hyperpriors`, :class:`PopulationData` and
:func:`population_model`.

For sources j = 1..N (non-centred: the sampler sees standard normals ``xi``, ``eta``; Papaspiliopoulos, Roberts
& Skold 2007, Stat. Sci. 22, 59):

    log M*_j   = m_j + s_j xi_j,  m_j = log M*_im,j - log10 mu_im,j,
                 s_j^2 = err_log_mstar_im,j^2 + (err_mu_im,j / (mu_im,j ln 10))^2     (errors in quadrature)
    log M_HI,j = alpha + beta (log M*_j - 10) + gamma log10(1 + z_j) + sigma eta_j
    S_j = mu_j M_HI,j / (49.7 D_L,j^2)   (METHOD.md "Forward model"),  mu_j ~ p_j(log mu | log M_HI) the
    lens-model mixture of the source's emulators, marginalised into L_j(log M_HI) (:mod:`.likelihood`).

gamma is 0 unless ``fit_gamma``. Two exact parametrisations of this posterior:

* :func:`population_model` (``"noncentred"``): latents alpha, beta, sigma (gamma) and per source xi_j, eta_j;
* :func:`population_model_marginal` (``"marginal"``, the default): given the population parameters log M_HI,j is
  Normal(alpha + beta (m_j - 10) + gamma log10(1 + z_j), tau_j^2), tau_j^2 = beta^2 s_j^2 + sigma^2 (the two
  Gaussian steps convolved), so the per-source latents are integrated out on the likelihood grid
  (:func:`~.likelihood.marginal_log_l`) and NUTS runs in 3 (4) dimensions; the shrunk log M_HI,j and log M*_j are
  then drawn exactly per posterior draw (:func:`hilens_infer.population.fit.fit_population`). No funnel, and the
  cost per gradient grows only linearly with N.
 Hyperpriors: alpha ~ Normal, beta ~ Normal, sigma ~ HalfNormal, gamma ~ Normal,
all settable; the defaults are centred on the z = 0 mean relation of Papastergis et al. (2012, ApJ 759, 138,
Fig. 19; ALFALFA alpha.40 x SDSS), log M_HI = 0.57 log M* + 3.75, i.e. alpha = 9.45 at log M* = 10, beta = 0.57.
Status of those numbers: as quoted in other public code (a Julia scaling-relation package whose doctest gives
M_HI(1e8 Msun) = 2.04e8, consistent with them); not checked against the paper's table here. The default widths
(alpha 1 dex, beta 0.5, sigma half-normal scale 0.5 dex) let the data, not the z = 0 relation, set the answer
at z ~ 1 (the default scatter scale covers the ~0.3 dex of local relations, e.g. Maddox et al. 2015).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from ..errors import InputError
from ..hi.scaling import relation_by_name
from .likelihood import interp_log_l, marginal_log_l

#: Papastergis et al. 2012 mean relation (module docstring): log M_HI = PAPASTERGIS2012_SLOPE log M* + ..._INTERCEPT
PAPASTERGIS2012_SLOPE = 0.57
PAPASTERGIS2012_INTERCEPT = 3.75
#: pivot of the relation [log10 Msun]: alpha is log M_HI at log M* = 10
LOG_MSTAR_PIVOT = 10.0


@dataclass(frozen=True)
class Hyperpriors:
    """Priors on the population parameters (module docstring). Means and widths in dex (beta dimensionless)."""

    alpha_mean: float = PAPASTERGIS2012_INTERCEPT + PAPASTERGIS2012_SLOPE * LOG_MSTAR_PIVOT
    alpha_sd: float = 1.0
    beta_mean: float = PAPASTERGIS2012_SLOPE
    beta_sd: float = 0.5
    sigma_scale: float = 0.5
    gamma_mean: float = 0.0
    gamma_sd: float = 2.0
    reference: str = ("Papastergis et al. 2012, ApJ 759, 138 (Fig. 19 mean relation, as quoted in other code; "
                      "not verified against the paper)")

    def __post_init__(self):
        for name in ("alpha_mean", "beta_mean", "gamma_mean"):
            if not math.isfinite(float(getattr(self, name))):
                raise InputError(f"hyperprior {name} must be finite, got {getattr(self, name)!r}")
        for name in ("alpha_sd", "beta_sd", "sigma_scale", "gamma_sd"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"hyperprior {name} must be finite and > 0, got {v!r}")

    def arrays(self) -> "HyperArrays":
        """The numbers as a pytree of JAX scalars (model arguments, so one compiled sampler serves all priors)."""
        return HyperArrays(*(jnp.asarray(float(getattr(self, k))) for k in HyperArrays._fields))

    def describe(self) -> dict:
        """The numbers and their reference (for provenance in outputs)."""
        return {"alpha": f"Normal({self.alpha_mean:g}, {self.alpha_sd:g})",
                "beta": f"Normal({self.beta_mean:g}, {self.beta_sd:g})",
                "sigma": f"HalfNormal({self.sigma_scale:g})",
                "gamma": f"Normal({self.gamma_mean:g}, {self.gamma_sd:g})",
                "centred_on": self.reference}


class HyperArrays(NamedTuple):
    """:class:`Hyperpriors` numbers as JAX scalars (same field names)."""

    alpha_mean: jnp.ndarray
    alpha_sd: jnp.ndarray
    beta_mean: jnp.ndarray
    beta_sd: jnp.ndarray
    sigma_scale: jnp.ndarray
    gamma_mean: jnp.ndarray
    gamma_sd: jnp.ndarray


def check_relation(relation, what: str = "relation") -> tuple:
    """``relation`` (alpha, beta, sigma[, gamma]) as a tuple of floats: three or four finite numbers, sigma >= 0,
    else an InputError naming ``what`` (the CLI's ``--relation``, or the Python argument)."""
    try:
        rel = tuple(float(v) for v in relation)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be (alpha, beta, sigma[, gamma]) numbers, got {relation!r}") from None
    if len(rel) not in (3, 4) or not all(math.isfinite(v) for v in rel) or rel[2] < 0:
        raise InputError(f"{what} must be (alpha, beta, sigma[, gamma]): finite numbers with sigma >= 0, got "
                         f"{relation!r}")
    return rel


def hyperpriors_from_relation(relation, *, log_mstar_range=(9.0, 11.0), alpha_sd: float = 0.1,
                              beta_sd: float = 0.1, sigma_scale: float | None = None, data_dir=None) -> Hyperpriors:
    """:class:`Hyperpriors` centred on a published M* -> M_HI relation, so that a population fit "under" that
    relation can be set against fits under others (``az.compare``, docs/inference-files.md).

    ``relation``: a name for :func:`hilens_infer.hi.scaling.relation_by_name` (``"maddox2015"``,
    ``"calette2018"``, ``"brown2017"``) or a relation object. Its mean log M_HI over ``log_mstar_range``
    [log10 Msun] (41 even nodes) is fitted by a least-squares line alpha + beta (log M* - 10), which sets
    ``alpha_mean`` and ``beta_mean`` (the population model is linear; the curvature of a tabulated relation is
    dropped); ``alpha_sd`` [dex] and ``beta_sd`` keep the fit close to that line (default 0.1 each);
    ``sigma_scale`` [dex] of the HalfNormal on the scatter defaults to the relation's mean scatter over the range.
    """
    rel = relation_by_name(relation, data_dir=data_dir)
    lo, hi = (float(v) for v in log_mstar_range)
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise InputError(f"log_mstar_range must be (lo, hi) [log10 Msun] with hi > lo, got {log_mstar_range!r}")
    xs = jnp.linspace(lo, hi, 41)
    mean, scatter = rel(xs)
    import numpy as np

    b, a = np.polyfit(np.asarray(xs) - LOG_MSTAR_PIVOT, np.asarray(mean), 1)
    desc = rel.describe()
    name = desc.get("relation", "relation")
    return Hyperpriors(alpha_mean=float(a), alpha_sd=float(alpha_sd), beta_mean=float(b), beta_sd=float(beta_sd),
                       sigma_scale=float(np.mean(np.asarray(scatter))) if sigma_scale is None else float(sigma_scale),
                       reference=f"{name}: {desc.get('source', '')} (least-squares line over log M* {lo:g}-{hi:g})")


def parse_hyperpriors(spec: str | None) -> Hyperpriors:
    """``"alpha=9.45,1;beta=0.57,0.5;sigma=0.5;gamma=0,2"`` (any subset) -> :class:`Hyperpriors`.

    ``"relation=NAME"`` (``maddox2015``, ``calette2018``, ``brown2017`` or a table path) starts from
    :func:`hyperpriors_from_relation` instead of the defaults; the other parts then override it
    (e.g. ``"relation=calette2018;sigma=0.3"``)."""
    if spec is None or not str(spec).strip():
        return Hyperpriors()
    kw = {}
    base = Hyperpriors()
    for part in str(spec).split(";"):
        if not part.strip():
            continue
        name, _, vals = part.partition("=")
        name = name.strip()
        if name == "relation":
            if not vals.strip():
                raise InputError(f"hyperprior {part!r}: expected relation=NAME (maddox2015, calette2018, brown2017)")
            base = hyperpriors_from_relation(vals.strip())
            continue
        try:
            nums = [float(v) for v in vals.split(",")]
        except ValueError:
            raise InputError(f"hyperprior {part!r}: numbers expected after '=' (e.g. alpha=9.45,1)") from None
        if name in ("alpha", "beta", "gamma") and len(nums) == 2:
            kw[f"{name}_mean"], kw[f"{name}_sd"] = nums
        elif name == "sigma" and len(nums) == 1:
            kw["sigma_scale"] = nums[0]
        else:
            raise InputError(f"hyperprior {part!r}: expected alpha=MEAN,SD, beta=MEAN,SD, gamma=MEAN,SD, sigma=SCALE "
                             f"or relation=NAME")
    from dataclasses import replace

    return replace(base, **kw)


class PopulationData(NamedTuple):
    """Arrays of the population model (leading axis: source).

    ``x_lo``, ``dx``: the likelihood grid start and step [log10 Msun]; ``log_l`` (N, n_x); ``mstar_mean``,
    ``mstar_sd`` (N,) [log10 Msun] (m_j, s_j of the module docstring); ``log1pz`` (N,) = log10(1 + z_j).
    """

    x_lo: float
    dx: float
    log_l: jnp.ndarray
    mstar_mean: jnp.ndarray
    mstar_sd: jnp.ndarray
    log1pz: jnp.ndarray


def population_model(data: PopulationData, hyper: HyperArrays, fit_gamma: bool = False):
    """NumPyro model (module docstring). Sites: ``alpha``, ``beta``, ``sigma`` (and ``gamma``), per source ``xi``,
    ``eta``; deterministic ``log_mstar``, ``log_mhi`` [log10 Msun]; factor ``flux_likelihood`` = sum_j log L_j."""
    n = data.log_l.shape[0]
    alpha = numpyro.sample("alpha", dist.Normal(hyper.alpha_mean, hyper.alpha_sd))
    beta = numpyro.sample("beta", dist.Normal(hyper.beta_mean, hyper.beta_sd))
    sigma = numpyro.sample("sigma", dist.HalfNormal(hyper.sigma_scale))
    gamma = numpyro.sample("gamma", dist.Normal(hyper.gamma_mean, hyper.gamma_sd)) if fit_gamma else 0.0
    with numpyro.plate("source", n):
        xi = numpyro.sample("xi", dist.Normal(0.0, 1.0))
        eta = numpyro.sample("eta", dist.Normal(0.0, 1.0))
        log_mstar = numpyro.deterministic("log_mstar", data.mstar_mean + data.mstar_sd * xi)
        # log M_HI = alpha + beta (log M* - 10) + gamma log10(1 + z) + sigma eta (module docstring)
        log_mhi = numpyro.deterministic(
            "log_mhi", alpha + beta * (log_mstar - LOG_MSTAR_PIVOT) + gamma * data.log1pz + sigma * eta)
        numpyro.factor("flux_likelihood", interp_log_l(data.x_lo, data.dx, data.log_l, log_mhi))


def relation_mean_sd(data: PopulationData, alpha, beta, sigma, gamma=0.0):
    """(mean, sd) [dex] of log M_HI,j given the population parameters with log M*_j integrated out (module
    docstring): mean = alpha + beta (m_j - 10) + gamma log10(1 + z_j), sd = sqrt(beta^2 s_j^2 + sigma^2)."""
    mean = alpha + beta * (data.mstar_mean - LOG_MSTAR_PIVOT) + gamma * data.log1pz
    sd = jnp.sqrt(beta * beta * data.mstar_sd * data.mstar_sd + sigma * sigma)
    return mean, sd


def population_model_marginal(data: PopulationData, hyper: HyperArrays, fit_gamma: bool = False):
    """NumPyro model with the per-source latents integrated out (module docstring). Sites: ``alpha``, ``beta``,
    ``sigma`` (and ``gamma``); factor ``flux_likelihood`` = sum_j log ∫ L_j(x) Normal(x | mean_j, sd_j) dx."""
    alpha = numpyro.sample("alpha", dist.Normal(hyper.alpha_mean, hyper.alpha_sd))
    beta = numpyro.sample("beta", dist.Normal(hyper.beta_mean, hyper.beta_sd))
    sigma = numpyro.sample("sigma", dist.HalfNormal(hyper.sigma_scale))
    gamma = numpyro.sample("gamma", dist.Normal(hyper.gamma_mean, hyper.gamma_sd)) if fit_gamma else 0.0
    mean, sd = relation_mean_sd(data, alpha, beta, sigma, gamma)
    numpyro.factor("flux_likelihood", jnp.sum(marginal_log_l(data.x_lo, data.dx, data.log_l, mean, sd)))
