"""The survey's report: ``report.md`` and its figures (every number from the run's own tables; the figures are
:mod:`hilens_infer.plots.survey`'s)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..hi.scaling import relation_by_name
from ..outputs import write_text_atomic
from ..plots import plot_flux_redshift, plot_mu_mhi_sample, plot_targets_on_sky, save_figure
from ..simulate import lens_label

__all__ = ["write_report", "top_ranking_table"]



def top_ranking_table(rows, ranking: dict, relations, top: int = 10) -> list:
    """Markdown lines: the top ``top`` targets of each relation side by side, with each one's rank under the
    others (how the choice of M* -> M_HI relation reorders the list)."""
    lines = []
    by_rel = {r: sorted(ranking, key=lambda n: ranking[n][r]["rank"])[:top] for r in relations}
    head = "| rank | " + " | ".join(f"{r} (flux Jy Hz; rank under {', '.join(o for o in relations if o != r)})"
                                    for r in relations) + " |"
    lines += [head, "|---|" + "---|" * len(relations)]
    for k in range(max(len(v) for v in by_rel.values()) if by_rel else 0):
        cells = []
        for r in relations:
            if k >= len(by_rel[r]):
                cells.append("")
                continue
            n = by_rel[r][k]
            others = ", ".join(str(ranking[n][o]["rank"]) for o in relations if o != r)
            cells.append(f"{n} ({ranking[n][r]['flux_jyhz_median']:.3g}; {others})")
        lines.append(f"| {k + 1} | " + " | ".join(cells) + " |")
    common = [len(set(by_rel[a]) & set(by_rel[b])) for i, a in enumerate(relations) for b in relations[i + 1:]]
    pairs = [f"{a}/{b}" for i, a in enumerate(relations) for b in relations[i + 1:]]
    lines.append("")
    lines.append("Targets the top-%d lists share: %s." % (top, ", ".join(f"{p} {c}" for p, c in zip(pairs, common))))
    return lines


def _fmt(v, nd=3):
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.{nd}g}"
    return str(v)


def write_report(res, cfg, out_dir, figures: bool = True) -> Path:
    """Write ``report.md`` (and ``figures/*.png`` unless ``figures`` is False) for a :class:`~.run.SurveyResult`."""
    out = Path(out_dir)
    figdir = out / "figures"
    lines = ["# HI lensing survey", ""]
    lines.append(f"{len(res.rows)} targets in {len(res.plans)} cluster field(s), ranked by the median predicted "
                 f"lensed HI flux under the **{cfg.relation}** M*-M_HI relation; {cfg.n} ray-traced HI disks per "
                 f"(target, lens model), seed {cfg.seed}. Tables: `targets.csv` / `targets.ecsv`, `ranking.csv`, "
                 f"`counts.csv`. Method: docs/survey.md.")
    lines.append("")
    rel = relation_by_name(cfg.relation)
    d = rel.describe()
    if not d.get("verified", True):
        lines.append(f"**Caveat: the {cfg.relation} relation's numbers are not verified** against the published "
                     f"table ({d.get('source', '')}); the report's alternative relations are published tables.")
        lines.append("")
    lines += ["## Relations compared", ""]
    for r in cfg.relations:
        dd = relation_by_name(r).describe()
        lines.append(f"- `{r}`: {dd.get('source', '')}" + (f"; {dd['scatter_note']}" if dd.get("scatter_note") else "")
                     + ("" if dd.get("verified", True) else " (**not verified**)"))
    lines += ["", "## Counts", ""]
    for p in res.plans:
        lines.append(f"**{p.input.cluster}** (selection through `{lens_label(p.input.selection_spec)}`; simulated "
                     f"through {', '.join('`' + lens_label(s) + '`' for s in p.input.lens_specs)}):")
        lines.append("")
        lines.append("| step | kept |")
        lines.append("|---|---|")
        for label, v in p.selection.counts:
            lines.append(f"| {label} | {v} |")
        lines.append(f"| covered by at least one lens model | {len(p.sources)} |")
        lines.append("")
        for n in p.notes:
            lines.append(f"- note: {n}")
        if p.notes:
            lines.append("")
    lines += ["## Top ten per cluster", ""]
    for p in res.plans:
        r = [d for d in res.rows if d["cluster"] == p.input.cluster][:10]
        lines.append(f"**{p.input.cluster}**")
        lines.append("")
        lines.append("| rank | name | z | log M* | log M_HI | mu_HI (16-84 %) | S_HI Jy Hz (16-84 %) | hours 5 sigma "
                     "(band) | team mu (n, min-max) |")
        lines.append("|---|---|---|---|---|---|---|---|---|")
        for d in r:
            lines.append(f"| {d['rank']} | {d['name']} | {d['z']:.3f}{' (spec)' if d['z_is_spec'] else ''} | "
                         f"{d['log_mstar']:.2f} | {d['log_mhi']:.2f} | {_fmt(d['mu_hi_median'])} "
                         f"({_fmt(d['mu_hi_lo68'])}-{_fmt(d['mu_hi_hi68'])}) | {_fmt(d['flux_jyhz_median'])} "
                         f"({_fmt(d['flux_jyhz_lo68'])}-{_fmt(d['flux_jyhz_hi68'])}) | {_fmt(d['hours_5sigma'])} "
                         f"({d['band']}) | {d['mu_cat_n_teams']}, {_fmt(d['mu_cat_min'])}-{_fmt(d['mu_cat_max'])} |")
        lines.append("")
    lines += ["## How the relation changes the top ten", ""]
    lines += top_ranking_table(res.rows, res.ranking, cfg.relations)
    lines.append("")
    if figures and res.rows:
        figdir.mkdir(parents=True, exist_ok=True)
        lines += ["## Figures", ""]
        fig = plot_flux_redshift(res.rows, cfg.flux_min_jyhz)
        save_figure(fig, figdir / "flux_vs_redshift.png", dpi=110, bbox_inches="tight")
        lines.append("![predicted flux vs redshift](figures/flux_vs_redshift.png)")
        for p in res.plans:
            c = p.input.cluster
            fig = plot_mu_mhi_sample(res.rows, c)
            save_figure(fig, figdir / f"mu_mhi_{c}.png", dpi=110, bbox_inches="tight")
            fig = plot_targets_on_sky(res.rows, c, p.input.selection_spec)
            save_figure(fig, figdir / f"sky_{c}.png", dpi=110, bbox_inches="tight")
            lines.append(f"![mu_HI vs M_HI, {c}](figures/mu_mhi_{c}.png) ![{c} on the sky](figures/sky_{c}.png)")
        lines.append("")
    lines += ["## Assumptions", "",
              "- Observing time: METHOD.md's MeerKAT formula for an unresolved source (A_gal = 0, a lower bound for "
              f"extended arcs), S/N {cfg.snr:g}, line width {cfg.width_kms:g} km/s, {cfg.antennas} antennas, the band "
              "(L or UHF) needing the least time; '-' where no MeerKAT band reaches nu_obs (z > 1.45)"
              + (f"; SEFD {cfg.sefd_jy:g} Jy given" if cfg.sefd_jy else "") + ".",
              "- Lens models pooled with equal weights; each target uses the models whose field covers it.",
              "- mu_HI from ray-traced HI disks (Obreschkow et al. 2009 profile, Wang et al. 2016 size) with PA, "
              "inclination and R_c drawn from METHOD.md's priors."]
    return write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
