"""``hilens survey``: a cluster field's galaxy catalogue -> ranked HI targets (``hilens_infer.survey``).

    hilens survey --cluster abell370 --catalogue PHOT.csv --magnifications MAG.cat --lens @abell370 --n 1000 --out DIR
    hilens survey --cluster abell370 --cluster abell2744 --data-dir ../shared/data/hff_pagul21 --out DIR

Several clusters in one call: repeat ``--cluster`` (then ``--catalogue``/``--magnifications`` either once per
cluster in the same order, or not at all with ``--data-dir``, the folder of the release's files; ``--lens``
once per cluster, its models separated by ``;``, or left out for ``@CLUSTER``). Running the same command again resumes (finished ensembles are
kept); a folder holding another survey is refused.
"""
from __future__ import annotations

from ._paths import output_dir

_HELP_REL = "M*->M_HI relation that ranks the targets: maddox2015 (default; numbers not verified), calette2018, " \
            "brown2017, or a table file"


def register(sub) -> None:
    """Add the ``survey`` command."""
    p = sub.add_parser("survey", help="find and rank the HI targets of cluster fields from a galaxy catalogue",
                       description="A cluster field's galaxy catalogue (Pagul et al. 2021) -> selection (i)-(vii) -> "
                                   "every target through every lens model -> ranked targets (docs/survey.md).")
    p.add_argument("--cluster", action="append", required=True, help="abell370, abell2744 or abells1063 (repeatable)")
    p.add_argument("--catalogue", action="append", default=None,
                   help="photometry CSV of the Pagul et al. 2021 release (one per --cluster)")
    p.add_argument("--magnifications", action="append", default=None,
                   help="the release's magnification .cat (one per --cluster; the teams' spread)")
    p.add_argument("--data-dir", default=None, help="folder with the release's files (instead of --catalogue/"
                                                    "--magnifications)")
    p.add_argument("--lens", action="append", default=None,
                   help="lens models of a cluster, separated by ';' (analytic specs hold commas), or @CLUSTER (one per "
                        "--cluster; default @CLUSTER)")
    p.add_argument("--select-model", action="append", default=None,
                   help="the lens model the selection uses (one per --cluster; default the first of --lens)")
    p.add_argument("--out", required=True, type=output_dir(), help="output folder (targets.csv, report.md, ...)")
    p.add_argument("--n", type=int, default=1000, help="draws per (target, lens model) (default 1000)")
    p.add_argument("--chunk", type=int, default=250, help="draws per chunk file (default 250)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--relation", default="maddox2015", help=_HELP_REL)
    p.add_argument("--compare", default="maddox2015,calette2018,brown2017",
                   help="relations the report compares (comma separated)")
    p.add_argument("--merge-kpc", type=float, default=5.0, help="source-plane merging radius, proper kpc (default 5)")
    p.add_argument("--flux-min", type=float, default=5.0, help="criterion (vii), Jy Hz (default 5)")
    p.add_argument("--max-targets", type=int, default=None,
                   help="keep the N brightest selected galaxies per cluster (quick runs)")
    p.add_argument("--snr", type=float, default=5.0, help="S/N of the observing time (default 5)")
    p.add_argument("--width-kms", type=float, default=200.0, help="line width for the observing time (default 200)")
    p.add_argument("--sefd-jy", type=float, default=None, help="SEFD per antenna, Jy (default: MeerKAT L/UHF)")
    p.add_argument("--workers", type=int, default=None, help="Dask worker processes (default: CPU cores)")
    p.add_argument("--scheduler", default=None, help="'sync' (this process), or a Dask scheduler address")
    p.add_argument("--emulators", action="store_true",
                   help="also fit each (target, model) emulator into OUT/emulators/ (for hilens reconstruct later)")
    p.add_argument("--no-figures", action="store_true", help="skip the report's figures")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run_survey_cli)


def run_survey_cli(args) -> int:
    """Parse, run :func:`hilens_infer.workflows.survey.survey_from_files`, print the first targets."""
    from ..survey import SurveyConfig
    from ..workflows.survey import survey_from_files

    rels = tuple(r.strip() for r in args.compare.split(",") if r.strip())
    cfg = SurveyConfig(n=args.n, chunk=args.chunk, seed=args.seed, relation=args.relation, relations=rels,
                       merge_kpc=args.merge_kpc, flux_min_jyhz=args.flux_min, snr=args.snr, width_kms=args.width_kms,
                       sefd_jy=args.sefd_jy, max_targets=args.max_targets,
                       emulators=args.emulators)
    res = survey_from_files(args.cluster, cfg, args.out, data_dir=args.data_dir, catalogues=args.catalogue,
                            magnifications=args.magnifications, lenses=args.lens, select_models=args.select_model,
                            scheduler=args.scheduler, n_workers=args.workers, progress=not args.quiet,
                            figures=not args.no_figures)
    for row in res.rows[:10]:
        print(f"{row['rank']:3d} {row['name']:<18s} z={row['z']:.3f} S={row['flux_jyhz_median']:.3g} Jy Hz "
              f"mu_HI={row['mu_hi_median']:.3g} t5={row['hours_5sigma']:.3g} h ({row['band']})")
    return 0
