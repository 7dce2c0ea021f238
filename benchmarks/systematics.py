"""Benchmark and table: the four profiled targets behind every team's lens model of their cluster.

Run:  .venv/bin/python benchmarks/systematics.py [--n 8000] [--out DIR] [--targets a370-great-arc ...]
                                                 [--markdown docs/lens-systematics-table.md]

For each target (models/sources: a370-great-arc, a370-triple-z1.06 behind @abell370; as1063-triple-z1.43 behind
@abells1063; a2744-triple-z1.69 behind @abell2744) this runs what ``hilens systematics SOURCE --lens @CLUSTER``
runs (:func:`hilens_infer.workflows.run_systematics`, resumable chunk files under ``--out``): every model
places the source from the source's own images, simulates ``--n`` draws over the mass range its field supports,
fits and validates its emulator, and the mock detection is reconstructed with each model alone and with the
mixtures. It prints, per (target, model), the wall seconds split into simulation (grids + evaluation, from the
chunk timings), emulator fit, validation and the share of the reconstructions, and the total against the target of
15 minutes for the four targets on two cores; then the table of mu_HI medians (68 %) at log M_HI 8.5 ... 10.5 per
model, the spread and outliers, and the mixture posteriors, also written as Markdown (``--markdown``).

Wall times on this shared 2-core VM vary by up to 2x with neighbours; rerun with ``--out`` kept to see the
resumed (cached chunks) cost separately.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TARGETS = {"a370-great-arc": "@abell370", "a370-triple-z1.06": "@abell370",
           "as1063-triple-z1.43": "@abells1063", "a2744-triple-z1.69": "@abell2744"}
TARGET_S = 15 * 60


def _fmt_mu(rec, k):
    m = rec["mu_median_at"][k]
    if m is None:
        return "-"
    return f"{m:.1f} ({rec['mu_lo68_at'][k]:.1f}-{rec['mu_hi68_at'][k]:.1f})"


def markdown(results: dict) -> str:
    """The Markdown table of every target x model (docs/lens-systematics.md)."""
    from hilens_infer.systematics import TABLE_MASSES, mass_key

    keys = [mass_key(m) for m in TABLE_MASSES]
    lines = []
    for src, d in results.items():
        lines.append(f"### {src}\n")
        lines.append("| model | team | method | source rms [\"] | log M_HI range | "
                     + " | ".join(f"mu @ {k}" for k in keys) + " | validation (KS p min, max dq dex) |")
        lines.append("|---|---|---|---|---|" + "---|" * len(keys) + "---|")
        for rec in d["models"]:
            v = rec["validation"]
            lines.append(f"| {rec['name']} | {rec['team']} | {rec['method']} | {rec['source_rms_arcsec']:.2f} | "
                         f"{rec['log_mhi_range'][0]:.2f}-{rec['log_mhi_range'][1]:.2f} | "
                         + " | ".join(_fmt_mu(rec, k) for k in keys)
                         + f" | {min(v['ks_pvalue']):.3f}, {v['max_abs_diff_dex']:.4f} |")
        sp = d["across_models"]["spread"]
        lines.append("| **max/min of medians** | | | | | " + " | ".join(
            f"{sp[k]['ratio_max_min']:.2f}" if sp[k].get("n_models", 0) > 1 else "-" for k in keys) + " | |")
        outl = {k: v for k, v in d["across_models"]["outliers"].items() if v}
        lines.append("")
        lines.append("Outside the others' 68 % band: " + ("; ".join(f"{k}: {', '.join(v)}" for k, v in outl.items())
                                                        if outl else "none") + ".")
        m = d["mock"]
        lines.append(f"Mock: log M_HI = {m['log_mhi']:.2f} behind {m['lens_label']} (mu_HI = {m['mu']:.2f}), "
                     f"S0 = {m['flux_obs_jyhz']:.1f} +- {m['sigma_jyhz']:.1f} Jy Hz; prior {d['reconstruction_prior']}.\n")
        lines.append("| posterior | log M_HI median | 68 % | P(model) |")
        lines.append("|---|---|---|---|")
        for name, p in d["posteriors"].items():
            probs = ", ".join(f"{k} {v:.2f}" for k, v in p.get("model_probabilities", {}).items())
            lines.append(f"| {name} | {p['log_mhi_median']:.3f} | {p['log_mhi_lo68']:.3f}-{p['log_mhi_hi68']:.3f} | "
                         f"{probs} |")
        if d.get("weights"):
            lines.append("")
            lines.append("Weights: " + "; ".join(f"{k}: " + ", ".join(f"{lab} {w:.2f}" for lab, w in ws.items())
                                                for k, ws in d["weights"].items()) + ".")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=8000, help="draws per (target, model) (default 8000)")
    ap.add_argument("--out", default="benchmark-systematics", help="output folder (chunk files are reused)")
    ap.add_argument("--targets", nargs="+", default=list(TARGETS), choices=list(TARGETS))
    ap.add_argument("--markdown", default=None, help="also write the Markdown table there")
    ap.add_argument("--image-weights", default="auto", help="auto | none (see hilens systematics)")
    args = ap.parse_args(argv)

    from hilens_infer.lens.registry import expand_lens_specs
    from hilens_infer.workflows import run_systematics

    out = Path(args.out)
    results, rows, scored = {}, [], {}
    t_all = time.perf_counter()
    for src in args.targets:
        specs = expand_lens_specs([TARGETS[src]])
        image_w = image_scores = None
        t0 = time.perf_counter()
        if args.image_weights != "none":
            from hilens_infer.systematics.weights import weights_from_images

            # one score table per cluster (the targets of a cluster share it)
            cl = TARGETS[src]
            if cl not in scored:
                scored[cl] = weights_from_images(specs, None, src, None, progress=print)
            got = scored[cl]
            image_w, image_scores = got if got is not None else (None, None)
        t_img = time.perf_counter() - t0
        res = run_systematics(src, specs, n=args.n, out_dir=out / src, image_weights=image_w,
                                  image_scores=image_scores, progress=print)
        d = res.to_dict()
        results[src] = d
        n_post = len(d["posteriors"])
        for rec in d["models"]:
            t = rec["timings_s"]
            rows.append((src, rec["name"], t.get("simulate_s", 0.0), t.get("fit_s", 0.0), t.get("validate_s", 0.0),
                         d["timings"]["reconstructions_s"] / len(d["models"]), t["total_s"]))
        print(f"[benchmark] {src}: image scoring {t_img:.1f} s, reconstructions ({n_post}) "
              f"{d['timings']['reconstructions_s']:.1f} s")
    wall = time.perf_counter() - t_all
    print()
    print(f"{'target':<22} {'model':<26} {'simulate':>9} {'fit':>7} {'validate':>9} {'recon/model':>12} {'total':>8}  [s]")
    for r in rows:
        print(f"{r[0]:<22} {r[1]:<26} {r[2]:9.1f} {r[3]:7.1f} {r[4]:9.1f} {r[5]:12.1f} {r[6]:8.1f}")
    print(f"\nall targets x all teams, n = {args.n}: {wall:.0f} s wall ({wall / 60:.1f} min; target "
          f"{TARGET_S / 60:.0f} min on 2 cores): ratio to target {wall / TARGET_S:.2f}")
    (out / "benchmark.json").write_text(json.dumps({"n": args.n, "wall_s": wall, "rows": rows, "results": results},
                                                   indent=1, default=float))
    md = markdown(results)
    print()
    print(md)
    if args.markdown:
        Path(args.markdown).write_text(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
