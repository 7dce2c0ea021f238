"""``hilens emulate`` as one call each: :func:`fit_emulator_file` (fit an emulator on SimulationSet chunks and write its
JSON) and :func:`validate_emulator_file` (an emulator JSON against SimulationSet chunks)."""
from __future__ import annotations
from ..emulator import Emulator, EmulatorConfig, EmulatorValidation, fit_emulator, load_emulator, validate_emulator
from ..plots import plot_pit, save_figure

__all__ = ["fit_emulator_file", "validate_emulator_file"]


def fit_emulator_file(paths, config: EmulatorConfig, out_path) -> tuple[Emulator, dict]:
    """Fit an emulator of p(log mu | log M_HI) on the SimulationSet chunks ``paths`` (one source and lens model;
    :func:`hilens_infer.emulator.fit_emulator`) and write it to the JSON file ``out_path``. Returns the emulator and
    a record of it: the file, source, lens model, z_source, the supported log10 M_HI range [log10 Msun], the number
    of draws, the fit's negative log-likelihood per draw [nats] and its loss."""
    emu = fit_emulator(paths, config)
    out = emu.save(out_path)
    info = {"emulator": str(out), "source": emu.source, "lens_model": emu.lens_model, "z_source": emu.z_source,
            "mhi_range": list(emu.mhi_range), "n_draws": emu.provenance.get("n_draws"),
            "nll_per_draw_nats": emu.fit_info.get("nll_per_draw_nats"), "loss": emu.fit_info.get("loss")}
    return emu, info


def validate_emulator_file(emulator_path, sims, *, n_bins: int = 5, figure=None) -> tuple[Emulator, EmulatorValidation]:
    """The emulator JSON ``emulator_path`` against the SimulationSet chunks ``sims`` in ``n_bins`` log M_HI bins
    (:func:`hilens_infer.emulator.validate_emulator`: PIT KS p-values, 16/50/84 % quantile differences [dex]);
    ``figure``: a PNG path for the PIT histograms. Returns the emulator and its validation."""
    emu = load_emulator(emulator_path)
    val = validate_emulator(emu, sims, n_bins=n_bins)
    if figure is not None:
        fig = plot_pit(val, title=f"{emu.source} / {emu.lens_model}")
        save_figure(fig, figure, dpi=110)
    return emu, val
