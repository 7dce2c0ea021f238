"""The figures docs/survey.md quotes for the survey's merging radius (5 kpc, not METHOD.md's 50 kpc).

Run:  .venv/bin/python benchmarks/survey_merging.py

For each cluster's candidates after criterion (vi) (Pagul et al. 2021, traced through the Williams v4 map): how
many have a redshift-compatible neighbour within 50 and 5 proper kpc in the source plane, the source-plane
separations of detections that SIMBAD names as images of one system, and the counts after merging at 50 and 5
kpc. Not a timing: a record of what the catalogue looks like at each radius.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np, warnings
warnings.simplefilter("ignore")
from hilens_infer.survey.pagul import *
from hilens_infer.sources import SelectionCriteria, select_candidates
from hilens_infer.lens.registry import load_lens
from hilens_infer.cosmology import default_cosmology
from hilens_infer.paths import shared_data_dir
cosmo = default_cosmology()
for cl in PAGUL_FIELDS:
    P = read_pagul_photometry(pagul_files(cl, shared_data_dir() / "hff_pagul21")[0], cl)
    crit = SelectionCriteria.for_cluster(cl, merge_kpc=0.0)
    lens = load_lens(f"{cl}-williams-v4")
    c = pagul_candidates(P, crit)
    r = select_candidates(c, lens, crit, cluster=cl)
    rows = np.nonzero(np.isfinite(r.arrays["beta"][:, 0]))[0]
    b = r.arrays["beta"][rows]; z = r.arrays["z"][rows]; kpa = np.asarray(cosmo.kpc_per_arcsec(z))
    d = np.hypot(b[:, None, 0] - b[None, :, 0], b[:, None, 1] - b[None, :, 1]) * 0.5 * (kpa[:, None] + kpa[None, :])
    zl, zh = c.z_lo[rows], c.z_hi[rows]
    ov = (zl[:, None] <= zh[None, :]) & (zl[None, :] <= zh[:, None])
    d[~ov] = np.inf; np.fill_diagonal(d, np.inf)
    nn = d.min(1)
    names = [c.system_names[i] for i in rows]
    sep = []
    for i in range(len(rows)):
        for j in range(i + 1, len(rows)):
            if names[i] and names[i] == names[j]:
                sep.append(np.hypot(*(b[i] - b[j])) * 0.5 * (kpa[i] + kpa[j]))
    sep = np.array(sep)
    print(f"{cl}: {len(rows)} candidates after (vi); with a z-compatible neighbour within 50 kpc: {int((nn < 50).sum())}, "
          f"within 5 kpc: {int((nn < 5).sum())}; pairs of one SIMBAD-named system: {sep.size}, source-plane separation "
          f"median {np.median(sep) if sep.size else float('nan'):.1f} kpc, {int((sep < 5).sum())} within 5 kpc")
    for mk in (50.0, 5.0):
        crit2 = SelectionCriteria.for_cluster(cl, merge_kpc=mk)
        r2 = select_candidates(c, lens, crit2, cluster=cl)
        print(f"   merge_kpc={mk:g}: {r2.counts[6][1]} -> {r2.counts[7][1]} after merging")
