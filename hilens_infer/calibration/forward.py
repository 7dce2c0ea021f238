"""The forward model of every calibration study, with FRESH ray-traced draws (never the emulator), so that
emulator error shows up as miscalibration (METHOD.md "Forward model"). A mock is built in three steps:

1. a truth log10 M_HI from the reconstruction prior (or fixed, for the bias experiment);
2. a fresh set of HI-disk nuisance parameters (METHOD.md priors: PA uniform on [0, 180) deg,
   i with density sin i, ln R_c ~ Normal(-0.1, 0.3); :func:`hilens_infer.simulate.draw_parameters`)
   ray traced on the cached source-plane grid (:func:`hilens_infer.simulate.magnify_draws`) -> mu_HI;
3. S_HI = mu_HI M_HI / (49.7 D_L^2) [Jy Hz] (METHOD.md "Forward model") and S0 ~ Normal(S_HI, sigma_S).

Holds :class:`ForwardModel` (steps 2-3), :func:`fresh_key` with its :data:`FRESH_KEY_TAG`, and the ray-tracer
settings :data:`FAST_GRID_SETTINGS`. Imports raytrace, simulate, sources and calibration.util only.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import jax
import numpy as np

from ..raytrace import GridSettings
from ..simulate import SimulationConfig, draw_parameters, load_lens_cached, magnify_draws, source_q_min
from ..sources import Source, load_source

#: folded into the study seed so that fresh draws never reuse a simulation chunk's random numbers (chunks use
#: NumPy's ``SeedSequence(seed, spawn_key=(k,))``; fresh draws seed NumPy from this JAX key's data instead)
FRESH_KEY_TAG = 0x5BC0FFEE & 0x7FFFFFFF
#: ray-tracer settings of the demo, the notebooks' quick mode and the calibration tests: the default
#: GridSettings except that nearly edge-on disks need only 1/8 of a pixel across their projected scale
#: length cos(i) r_d instead of 1/2 (``min_pixels_per_thickness``), so draws with cos i < 1/4 are traced on
#: pixels up to 4x coarser than the default. Calibration studies are unaffected because the simulations and
#: the fresh mocks share the settings. Measured against the default for the demo source at i = 85-89 deg
#: (log M_HI 8.2 and 9.8): |d mu| / mu <= 0.19 %; next to a caustic cusp of the SIE + shear test lens at
#: i = 80-90 deg (log M_HI 9) it reaches 1.4 % (session 3), and 3.3 % for an SIS's image at i = 86.5 deg
#: (tests/test_calibration.py, session 6), so it is not the default.
FAST_GRID_SETTINGS = GridSettings(min_pixels_per_thickness=0.125)


@dataclass
class ForwardModel:
    """One source behind one lens model, ray traced afresh for every mock (module docstring, steps 2-3).

    ``source``: a :class:`~hilens_infer.sources.Source` or SOURCE spec; ``lens_spec``: what
    :func:`hilens_infer.lens.registry.load_lens` accepts (the lens is loaded through the per-process
    cache of :mod:`hilens_infer.simulate`); ``config``: the :class:`SimulationConfig` of the source's
    simulations (its ray-tracer ``settings``, ``nuisance`` priors, ``position`` mode,
    ``cosmology`` and mass ``prior``, which fixes the grids). With the same config and lens spec the
    source-plane grids are those of :func:`hilens_infer.simulate.simulate` (shared through its grid cache).
    """

    source: Source | str
    lens_spec: str
    config: SimulationConfig = field(default_factory=SimulationConfig)
    z_lens: float | None = None

    def __post_init__(self):
        self.source = load_source(self.source)
        self.lens_spec = str(self.lens_spec).strip()
        self.lens = load_lens_cached(self.lens_spec, self.z_lens, None)
        self.cosmo = self.config.cosmo
        self.centre = self.source.source_offsets(self.lens, self.cosmo, self.config.position)
        self.log_c = self.cosmo.log_flux_constant(self.source.z)

    @property
    def z_source(self) -> float:
        """Source redshift."""
        return float(self.source.z)

    @property
    def name(self) -> str:
        """``source / lens label`` for tables."""
        from ..simulate import lens_label

        return f"{self.source.name} / {lens_label(self.lens_spec)}"

    def flux_jyhz(self, log_mhi, mu) -> np.ndarray:
        """S_HI [Jy Hz] = mu 10^log_mhi / (49.7 D_L^2) (METHOD.md "Forward model")."""
        return np.asarray(self.cosmo.hi_flux_jyhz(np.asarray(log_mhi, float), np.asarray(mu, float), self.source.z),
                          float)

    def draw(self, key, log_mhi) -> dict:
        """Fresh ray-traced disks at the given log10 M_HI [Msun] (one per element).

        Nuisance parameters from ``config.nuisance`` and the source's orientation (METHOD.md priors,
        :func:`~hilens_infer.simulate.draw_parameters`; the mass draw is replaced by ``log_mhi``),
        traced with :func:`~hilens_infer.simulate.magnify_draws` on the simulation's grids. Returns
        NumPy arrays ``log_mhi``, ``r_c``, ``inc_deg`` [deg], ``pa_deg`` [deg E of N], ``mu``,
        ``r_d_kpc`` [kpc] and ``flux_jyhz`` (S_HI [Jy Hz]).
        """
        x = np.atleast_1d(np.asarray(log_mhi, float))
        mp = self.config.mass_prior(self.source)
        d = draw_parameters(key, x.size, mp, self.source, self.config.nuisance)
        d["log_mhi"] = x
        d.pop("log_mstar", None)
        res = magnify_draws(self.lens, self.source.z, self.centre, d, self.config.settings, self.cosmo,
                            self.config.nuisance, cache_key=(self.lens_spec, self.z_lens, None),
                            log_mhi_range=mp.support(), q_min=source_q_min(self.source),
                            tabulation=self.config.tabulation)
        d["mu"] = res["mu"]
        d["r_d_kpc"] = res["r_d_kpc"]
        d["flux_jyhz"] = self.flux_jyhz(x, res["mu"])
        return d


def fresh_key(seed: int, stream: int = 0):
    """The JAX key of fresh draws for study ``seed``: fold_in(fold_in(PRNGKey(seed), FRESH_KEY_TAG), stream)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(int(seed)), FRESH_KEY_TAG), int(stream))
