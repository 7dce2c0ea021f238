"""``hilens survey``: from a cluster field's galaxy catalogue to ranked HI targets, end to end.

Per cluster (:class:`ClusterInput`): read the catalogue (:mod:`.pagul`), select with criteria (i)-(vii)
through the *selection model* (``catalog.select_candidates``), and, for every selected galaxy and every lens
model of the cluster that covers it, simulate an ensemble of ray-traced HI disks (the campaign machinery:
Dask workers, atomic chunk files, resumable), then predict its lensed flux under each M* -> M_HI relation
(:mod:`.predict`). The output folder holds:

* ``survey.json``: the manifest (configuration, inputs and their SHA-256, version); a later run into the same
  folder resumes only when it matches, and is refused otherwise (results are never mixed);
* ``ensembles/<cluster>/``: the chunk files (a killed run loses at most the chunks in flight);
* ``sources/<cluster>/<name>.toml``: the selected galaxies as Source records;
* ``targets.csv`` and ``targets.ecsv`` (the same table with units), ranked by median predicted flux under
  the chosen relation; ``ranking.csv`` (the rank of every target under each relation); ``counts.csv``;
* ``report.md`` with its figures (:mod:`.report`).
"""
from __future__ import annotations

import hashlib
import json
import math
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .._version import __version__
from ..constants import NU_HI_MHZ
from ..cosmology import default_cosmology
from ..emulator import fit_emulator, load_emulator
from ..errors import FileFormatError, FootprintError, FootprintWarning, HilensError, InputError
from ..hi.scaling import relation_by_name
from ..lens.base import model_footprint
from ..lens.registry import builtin_lenses, lens_catalogue
from ..lens.tabulated import LensTabulation
from ..outputs import check_output_dir, write_text_atomic
from ..raytrace import GridSettings
from ..simset import parse_prior_attr
from ..simulate import (CampaignTask, SimulationConfig, find_chunks, lens_label, lens_tag, load_lens_cached, open_ensemble,
                        run_tasks)
from ..simulate.priors import MassPrior
from ..simulate.support import mass_support
from ..sources import (CLUSTER_REDSHIFTS, SelectionCriteria, SelectionResult, Source, model_magnification,
                       select_candidates, write_source)
from .pagul import (PagulCriteria, cluster_key, PagulMagnifications, check_pair, pagul_candidates,
                    read_pagul_magnifications, read_pagul_photometry)
from .predict import FluxPrediction, ModelDraws, best_hours, predict_flux, proposal_for
from .report import write_report

__all__ = ["SurveyConfig", "ClusterInput", "ClusterPlan", "SurveyResult", "plan_cluster", "run_survey",
           "team_spread", "TARGET_COLUMNS", "RELATIONS"]

#: the M* -> M_HI relations a survey compares (names of :func:`hi.scaling.relation_by_name`)
RELATIONS = ("maddox2015", "calette2018", "brown2017")
#: the leading columns of targets.csv, in order (then per-model mu_HI medians, then the catalogue's spread)
TARGET_COLUMNS = ("rank", "cluster", "id", "name", "ra", "dec", "z", "z_is_spec", "log_mstar", "log_mstar_app",
                  "mu_im", "log_mhi", "log_mhi_lo68", "log_mhi_hi68", "mu_hi_median", "mu_hi_lo68", "mu_hi_hi68",
                  "flux_jyhz_median", "flux_jyhz_lo68", "flux_jyhz_hi68", "hours_5sigma", "band", "nu_obs_mhz",
                  "n_models", "models", "models_left_out", "ess_min", "prior_beyond_support", "merged_ids")
_UNITS = {"ra": "deg", "dec": "deg", "log_mstar": "dex(solMass)", "log_mstar_app": "dex(solMass)",
          "log_mhi": "dex(solMass)", "log_mhi_lo68": "dex(solMass)", "log_mhi_hi68": "dex(solMass)",
          "flux_jyhz_median": "Jy Hz", "flux_jyhz_lo68": "Jy Hz", "flux_jyhz_hi68": "Jy Hz", "hours_5sigma": "h",
          "nu_obs_mhz": "MHz"}


@dataclass(frozen=True)
class SurveyConfig:
    """What fixes a survey's numbers.

    ``n`` draws per (source, model) ensemble in chunks of ``chunk``, ``seed``; ``relation`` (the one that ranks
    the targets) and ``relations`` (all compared in the report; ``relation`` must be one of them);
    ``merge_kpc``: source-plane distance [proper kpc] within which detections at compatible redshifts are one
    galaxy (5 kpc; docs/survey.md says why not METHOD.md's 50 kpc in a catalogue this deep); ``flux_min_jyhz``
    (criterion (vii), 5 Jy Hz); ``snr``, ``width_kms`` (the line width for the observing time), ``sefd_jy``
    (None: MeerKAT L/UHF presets), ``antennas``; ``max_targets``: keep only the N selected galaxies of each
    cluster with the largest selection-time flux (quick runs; None: all); ``settings`` (ray-tracer accuracy);
    ``photometry`` (:class:`~.pagul.PagulCriteria`); ``table_pixel_arcsec``: node spacing of the deflection
    tables of Lenstool models (0.2": 4x fewer nodes than the simulations' 0.1" default, mu within 3e-4 of it,
    docs/survey.md); ``emulators``: also fit p(log mu | log M_HI) of every (target, model) ensemble into
    ``DIR/emulators/<cluster>/`` (not needed to rank; what ``hilens reconstruct`` takes once a flux is measured).
    """

    n: int = 1000
    chunk: int = 250
    seed: int = 0
    relation: str = "maddox2015"
    relations: tuple = RELATIONS
    merge_kpc: float = 5.0
    flux_min_jyhz: float = 5.0
    snr: float = 5.0
    width_kms: float = 200.0
    sefd_jy: float | None = None
    antennas: int = 60
    max_targets: int | None = None
    settings: GridSettings = field(default_factory=GridSettings)
    photometry: PagulCriteria = field(default_factory=PagulCriteria)
    table_pixel_arcsec: float = 0.2
    emulators: bool = False

    def __post_init__(self):
        for name in ("n", "chunk", "antennas"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise InputError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.max_targets is not None and (isinstance(self.max_targets, bool) or int(self.max_targets) < 1):
            raise InputError(f"max_targets must be a positive integer or None, got {self.max_targets!r}")
        for name in ("merge_kpc", "flux_min_jyhz", "snr", "width_kms", "table_pixel_arcsec"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a finite number > 0, got {v!r}")
        if self.sefd_jy is not None and not (math.isfinite(self.sefd_jy) and self.sefd_jy > 0):
            raise InputError(f"sefd_jy must be a finite number > 0 (Jy) or None, got {self.sefd_jy!r}")
        rels = tuple(str(r) for r in self.relations)
        object.__setattr__(self, "relations", rels)
        if str(self.relation) not in rels:
            object.__setattr__(self, "relations", (str(self.relation),) + rels)

    def to_dict(self) -> dict:
        """JSON-ready dict (the manifest)."""
        d = asdict(self)
        d["settings"] = {k: v for k, v in asdict(self.settings).items()}
        return json.loads(json.dumps(d, default=str))


@dataclass(frozen=True)
class ClusterInput:
    """One cluster's inputs: ``cluster`` (``abell370``, ...), ``photometry`` (the CSV), ``magnifications`` (the
    .cat, optional: the team spread), ``lens_specs`` (every model to simulate, e.g. from ``@abell370``) and
    ``select_model`` (the one the selection uses: footprint, mu_im, source plane; default the first spec)."""

    cluster: str
    photometry: str
    lens_specs: tuple
    magnifications: str | None = None
    select_model: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "cluster", cluster_key(self.cluster))
        if not self.lens_specs:
            raise InputError(f"cluster {self.cluster}: no lens model given (--lens)")
        object.__setattr__(self, "lens_specs", tuple(str(s) for s in self.lens_specs))
        if self.select_model is not None and self.select_model not in self.lens_specs:
            raise InputError(f"cluster {self.cluster}: --select-model {self.select_model!r} is not one of the lens "
                             f"models ({', '.join(self.lens_specs)})")

    @property
    def selection_spec(self) -> str:
        """The lens spec the selection uses."""
        return self.select_model or self.lens_specs[0]


@dataclass
class ClusterPlan:
    """A cluster after selection: the :class:`SelectionResult`, the kept ``sources``, per source the models
    covering it (``coverage``: name -> [spec]) with their mu_im (``mu_im``: name -> {spec: mu}), the proposal
    (``proposal``: name -> the uniform range (lo, hi) of log10 M_HI), the campaign ``tasks``, the catalogue's team ``spread`` (detection id ->
    numbers), the models that do not cover a source and why (``uncovered``), ``notes`` and ``row_of`` (name ->
    the selection's catalogue row)."""

    input: ClusterInput
    selection: SelectionResult
    sources: list
    coverage: dict
    mu_im: dict
    proposal: dict
    tasks: list
    spread: dict
    uncovered: dict
    notes: list
    row_of: dict = field(default_factory=dict)


@dataclass
class SurveyResult:
    """What :func:`run_survey` made: ``rows`` (targets, ranked), ``ranking`` (name -> {relation: rank}),
    ``counts`` (rows of counts.csv), ``plans`` (per cluster), ``paths`` (written files), ``seconds`` and the
    campaign ``report``s."""

    rows: list
    ranking: dict
    counts: list
    plans: list
    paths: dict
    seconds: float
    reports: list


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def team_spread(mags: PagulMagnifications | None, ids) -> dict:
    """Per detection id: the catalogue's point magnifications over the teams (one value per team: the median
    of its versions' columns) as ``{"n_teams", "median", "min", "max", "scatter_dex"}`` (NaN where none)."""
    out = {}
    if mags is None:
        return out
    on = mags.on(ids)
    teams: dict = {}
    for label in mags.models:
        teams.setdefault(label.split("/")[0], []).append(label)
    for j, i in enumerate(ids):
        vals = []
        for labels in teams.values():
            v = np.array([on[lab][j] for lab in labels])
            v = v[np.isfinite(v)]
            if v.size:
                vals.append(float(np.median(v)))
        v = np.array(vals)
        out[int(i)] = {"n_teams": int(v.size), "median": float(np.median(v)) if v.size else float("nan"),
                       "min": float(v.min()) if v.size else float("nan"),
                       "max": float(v.max()) if v.size else float("nan"),
                       "scatter_dex": float(np.std(np.log10(v))) if v.size > 1 else float("nan")}
    return out


def model_image_catalogues(lens_specs) -> list:
    """(spec, path) of the multiple-image catalogue of each built-in lens descriptor among ``lens_specs`` that
    names one (``images`` key) and whose file exists: the teams' own image systems link detections."""
    names = set(builtin_lenses())
    out = []
    by_name = {Path(d.path).stem: d for d in lens_catalogue()}
    for spec in lens_specs:
        head = str(spec).split("#", 1)[0]
        d = by_name.get(head) if head in names else None
        p = d.data_path("images") if d is not None else None
        if p is not None and p.is_file():
            out.append((str(spec), p))
    return out


def plan_cluster(ci: ClusterInput, cfg: SurveyConfig, ens_dir, resume: bool = False,
                 relations: dict | None = None) -> ClusterPlan:
    """Read, select and plan one cluster (module docstring); nothing is ray traced here but the selection's
    point magnifications and source-plane positions. ``relations``: name -> relation for ``cfg.relations``
    (default: read with :func:`hi.scaling.relation_by_name`)."""
    relations = relations or {r: relation_by_name(r) for r in cfg.relations}
    cosmo = default_cosmology()
    phot = read_pagul_photometry(ci.photometry, ci.cluster)
    mags = None
    if ci.magnifications:
        mags = read_pagul_magnifications(ci.magnifications, ci.cluster)
        check_pair(phot, mags)
    crit = SelectionCriteria.for_cluster(ci.cluster, merge_kpc=cfg.merge_kpc, flux_min_jyhz=cfg.flux_min_jyhz,
                                         relation=relations[cfg.relation])
    lenses = {}
    for spec in ci.lens_specs:
        lens = load_lens_cached(spec)
        if abs(float(lens.z_lens) - CLUSTER_REDSHIFTS[ci.cluster]) > 0.01:
            raise InputError(f"--lens {spec}: z_lens = {float(lens.z_lens):g}, but {ci.cluster} is at "
                             f"z = {CLUSTER_REDSHIFTS[ci.cluster]:g} (a model of another cluster?)")
        lenses[spec] = lens
    sel_lens = lenses[ci.selection_spec]
    cand = pagul_candidates(phot, crit, cfg.photometry)
    image_cats = model_image_catalogues(ci.lens_specs)
    sel = select_candidates(cand, sel_lens, crit, cluster=ci.cluster, lens_spec=ci.selection_spec, cosmology=cosmo,
                            image_catalogue=[p for _, p in image_cats] or None)
    kept = list(zip(sel.selected, sel.sources))
    if cfg.max_targets is not None and len(kept) > cfg.max_targets:
        kept.sort(key=lambda t: -float(sel.arrays["flux_pred_jyhz"][t[0]]))
        kept = sorted(kept[:cfg.max_targets], key=lambda t: t[0])
    rels = list(relations.values())
    coverage, mu_im, proposal, uncovered, tasks = {}, {}, {}, {}, []
    notes = [f"multiple images linked by {lens_label(s)}'s image catalogue {p.name}" for s, p in image_cats]
    sources = []
    for row, src in kept:
        cov, mus = [], {}
        m_sel = src.log_mstar_image - math.log10(src.mu_image)
        qlo, qhi = proposal_for(rels, [m_sel], float(src.log_mstar_image_err or 0.0))
        for spec, lens in lenses.items():
            try:
                centre = src.source_offsets(lens, cosmo)
                if model_footprint(lens) is not None:
                    # a map too small for the smallest disks of the prior: the ensemble would refuse it (a
                    # narrowed range is fine: the chunks record it, and the prediction reads it from them)
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", FootprintWarning)
                        mass_support(lens, src.z, centre, MassPrior("uniform", qlo, qhi), cfg.settings,
                                     cosmology=cosmo, what=f"source {src.name}")
            except (FootprintError, HilensError) as exc:
                uncovered.setdefault(src.name, {})[spec] = str(exc).splitlines()[0][:200]
                continue
            x, y = lens.frame.to_offsets(src.images[0].ra_deg, src.images[0].dec_deg)
            m = float(model_magnification(lens, [float(x)], [float(y)], src.z, cosmo)[0])
            if not (math.isfinite(m) and m > 0):
                uncovered.setdefault(src.name, {})[spec] = f"point magnification {m!r} at the image"
                continue
            cov.append(spec)
            mus[spec] = m
        if not cov:
            notes.append(f"{src.name}: no lens model covers it ({'; '.join(uncovered.get(src.name, {}).values())})")
            continue
        sources.append(src)
        coverage[src.name], mu_im[src.name] = cov, mus
        ms = [src.log_mstar_image - math.log10(mus[s]) for s in cov]
        qlo, qhi = proposal_for(rels, ms, float(src.log_mstar_image_err or 0.0))
        proposal[src.name] = (qlo, qhi)
        conf = SimulationConfig(n=cfg.n, chunk=cfg.chunk, prior=f"uniform:{qlo:.3f},{qhi:.3f}", seed=cfg.seed,
                                settings=cfg.settings, position="auto", cosmology=cosmo,
                                tabulation=LensTabulation(pixel_arcsec=cfg.table_pixel_arcsec))
        for spec in cov:
            tasks.append(CampaignTask(src, spec, conf, str(ens_dir), None, None, resume))
    spread = team_spread(mags, [int(s.images[0].id) for s in sources])
    if mags is not None:
        notes += [f"{Path(mags.path).name}: {n}" for n in mags.notes]
    return ClusterPlan(ci, sel, sources, coverage, mu_im, proposal, tasks, spread, uncovered, notes,
                       {src.name: int(row) for row, src in kept})


def _model_cannot_hold(error: str) -> bool:
    """True for a task error that says the lens model cannot hold the target (an input or footprint error of the
    ray tracer, e.g. no image found inside the model's field): the target is left out of that model, said in the
    report. Anything else (a crashed worker, a bug) fails the survey."""
    return error.startswith(("InputError:", "FootprintError:"))


def _draws_of(plan: ClusterPlan, ens_dir) -> dict:
    """name -> [ModelDraws] from the ensemble chunk files."""
    chunks = find_chunks(ens_dir)
    out = {}
    for src in plan.sources:
        lst = []
        for spec in plan.coverage[src.name]:
            paths = chunks.get((src.name, lens_tag(spec)))
            if not paths:
                raise FileFormatError(ens_dir, f"no chunk files of {src.name} x {lens_label(spec)} (the campaign failed "
                                               f"for it: see the messages above)")
            ds = open_ensemble(paths)
            kind, vals = parse_prior_attr(str(ds.attrs["prior"]))
            qlo, qhi = plan.proposal[src.name]
            # a finite map may have narrowed the range from above (simulate.support); nothing else may differ
            if kind != "uniform" or len(vals) != 2 or abs(vals[0] - qlo) > 1e-9 or not vals[1] <= qhi + 1e-9:
                raise FileFormatError(paths[0], f"ensemble prior {ds.attrs['prior']!r} is not this survey's proposal "
                                                f"uniform:{qlo:.3f},{qhi:.3f}")
            lm = np.asarray(ds["log_mhi"].values, float)
            if lm.min() < vals[0] - 1e-9 or lm.max() > vals[1] + 1e-9:
                raise FileFormatError(paths[0], f"draws outside the recorded prior {ds.attrs['prior']!r}")
            lst.append(ModelDraws(lens_label(spec), lm,
                                  np.asarray(ds["mu"].values, float), np.asarray(ds["flux_jyhz"].values, float),
                                  float(vals[0]), float(vals[1]),
                                  src.log_mstar_image - math.log10(plan.mu_im[src.name][spec])))
        out[src.name] = lst
    return out


def fit_survey_emulators(plans, out_dir, log=print, progress: bool = True) -> int:
    """Fit the emulator of every (target, covering model) ensemble of ``plans`` into
    ``<out_dir>/emulators/<cluster>/<source>__<lens tag>.json``; a file already there whose provenance carries the
    ensemble's ``config_hash`` is kept (resume). Returns the number fitted now."""
    out = Path(out_dir)
    todo = []
    for plan in plans:
        chunks = find_chunks(out / "ensembles" / plan.input.cluster)
        for src in plan.sources:
            for spec in plan.coverage[src.name]:
                paths = chunks.get((src.name, lens_tag(spec)))
                if paths:
                    todo.append((plan.input.cluster, src.name, spec, paths))
    n = 0
    it = todo
    if progress:
        from tqdm import tqdm

        it = tqdm(todo, desc="emulators", unit="fit")
    for cluster, name, spec, paths in it:
        target = out / "emulators" / cluster / f"{name}__{lens_tag(spec)}.json"
        chash = str(open_ensemble(paths[:1]).attrs.get("config_hash", ""))
        if target.is_file():
            try:
                if str(load_emulator(target).provenance.get("config_hash", "")) == chash:
                    continue
            except (HilensError, OSError, ValueError):
                pass  # unreadable or stale: fitted again below
        target.parent.mkdir(parents=True, exist_ok=True)
        fit_emulator(paths).save(target)
        n += 1
    return n


def _target_row(plan: ClusterPlan, src: Source, pred: FluxPrediction, cfg: SurveyConfig) -> dict:
    sel = plan.selection
    det = int(src.images[0].id)
    r = plan.row_of[src.name]
    sel_spec = plan.input.selection_spec
    f50 = float(pred.flux_q[1])
    hours, band = best_hours(f50, src.z, cfg.snr, cfg.width_kms, cfg.sefd_jy, cfg.antennas) if f50 > 0 else \
        (float("nan"), "none")
    sp = plan.spread.get(det, {})
    row = {"rank": 0, "cluster": plan.input.cluster, "id": det, "name": src.name,
           "ra": float(src.images[0].ra_deg), "dec": float(src.images[0].dec_deg), "z": float(src.z),
           "z_is_spec": src.extra["catalogue"]["z_kind"] == "spec",
           "log_mstar": float(sel.arrays["log_mstar_int"][r]), "log_mstar_app": float(src.log_mstar_image),
           "mu_im": float(plan.mu_im[src.name].get(sel_spec, sel.arrays["mu_im"][r])),
           "log_mhi": float(pred.log_mhi_q[1]), "log_mhi_lo68": float(pred.log_mhi_q[0]),
           "log_mhi_hi68": float(pred.log_mhi_q[2]), "mu_hi_median": float(pred.mu_q[1]),
           "mu_hi_lo68": float(pred.mu_q[0]), "mu_hi_hi68": float(pred.mu_q[2]), "flux_jyhz_median": f50,
           "flux_jyhz_lo68": float(pred.flux_q[0]), "flux_jyhz_hi68": float(pred.flux_q[2]),
           "hours_5sigma": float(hours), "band": band, "nu_obs_mhz": NU_HI_MHZ / (1 + src.z),
           "n_models": sum(1 for v in pred.per_model.values() if v["used"]),
           "models": ";".join(m for m, v in pred.per_model.items() if v["used"]),
           "models_left_out": ";".join(
               f"{m} (field holds {100 * (1 - v['prior_beyond_support']):.0f} % of the prior)"
               for m, v in pred.per_model.items() if not v["used"]), "ess_min": float(pred.ess),
           "prior_beyond_support": float(pred.beyond_support),
           "merged_ids": ";".join(str(v) for v in src.extra["catalogue"]["merged_ids"])}
    for spec in plan.input.lens_specs:
        lab = lens_label(spec)
        row[f"mu_hi_median__{lab}"] = pred.per_model[lab]["mu_median"] if lab in pred.per_model else float("nan")
    row.update({"mu_cat_n_teams": sp.get("n_teams", 0), "mu_cat_median": sp.get("median", float("nan")),
                "mu_cat_min": sp.get("min", float("nan")), "mu_cat_max": sp.get("max", float("nan")),
                "mu_cat_scatter_dex": sp.get("scatter_dex", float("nan"))})
    return row


def _manifest(inputs, cfg: SurveyConfig) -> dict:
    return {"format": "hilens-survey", "format_version": 1, "hilens_version": __version__, "config": cfg.to_dict(),
            "clusters": [{"cluster": ci.cluster, "photometry": str(Path(ci.photometry).resolve()),
                          "photometry_sha256": _sha256(ci.photometry),
                          "magnifications": str(Path(ci.magnifications).resolve()) if ci.magnifications else None,
                          "magnifications_sha256": _sha256(ci.magnifications) if ci.magnifications else None,
                          "lens_specs": list(ci.lens_specs), "select_model": ci.selection_spec} for ci in inputs]}


def _check_out(out_dir: Path, manifest: dict) -> bool:
    """True to resume (a matching manifest), False for a fresh folder; refuses a folder of another survey."""
    mf = out_dir / "survey.json"
    if mf.is_file():
        try:
            old = json.loads(mf.read_text())
        except (OSError, ValueError) as exc:
            raise FileFormatError(mf, f"not a readable survey manifest ({exc}): choose another --out") from None
        def strip(m):  # what may differ on a resume: the version, and whether emulators are fitted too
            m = {k: v for k, v in m.items() if k != "hilens_version"}
            m["config"] = {k: v for k, v in dict(m.get("config", {})).items() if k != "emulators"}
            return m

        if strip(old) != strip(manifest):
            diff = [k for k in ("config", "clusters") if old.get(k) != manifest.get(k)]
            raise InputError(f"--out {out_dir} holds another survey ({', '.join(diff) or 'format'} differ; see "
                             f"{mf}): results are never mixed; choose another --out or delete the folder")
        return True
    if out_dir.exists() and any(out_dir.iterdir()):
        raise InputError(f"--out {out_dir} exists and is not empty (no survey.json): choose an empty or new folder")
    return False


def run_survey(inputs, cfg: SurveyConfig, out_dir, *, scheduler: str | None = None, n_workers: int | None = None,
               progress: bool = True, log=print, figures: bool = True) -> SurveyResult:
    """Run a survey (module docstring) of ``inputs`` (:class:`ClusterInput`, one per cluster) into ``out_dir``.

    ``scheduler``: as :func:`hilens_infer.simulate.run_tasks` (None: a local Dask cluster of ``n_workers``
    processes; "sync": in this process). A run into a folder with a matching ``survey.json`` resumes (finished
    ensembles are kept). ``log``: where progress lines go. Returns a :class:`SurveyResult`.
    """
    t0 = time.perf_counter()
    inputs = list(inputs)
    if not inputs:
        raise InputError("a survey needs at least one cluster")
    names = [ci.cluster for ci in inputs]
    if len(set(names)) != len(names):
        raise InputError(f"cluster given twice: {', '.join(sorted({n for n in names if names.count(n) > 1}))}")
    rels = {r: relation_by_name(r) for r in cfg.relations}  # read (and checked) before any work
    out = Path(out_dir)
    manifest = _manifest(inputs, cfg)
    resume = _check_out(out, manifest)
    check_output_dir(out)
    plans, reports = [], []
    for ci in inputs:  # nothing is written before every cluster is planned (a bad input leaves the folder as it was)
        log(f"[{ci.cluster}] selecting from {Path(ci.photometry).name} through {lens_label(ci.selection_spec)}")
        plan = plan_cluster(ci, cfg, out / "ensembles" / ci.cluster, resume, rels)
        log("\n".join(f"  {k:<90s} {v:5d}" for k, v in plan.selection.counts))
        log(f"  -> {len(plan.sources)} targets x their covering models = {len(plan.tasks)} ensembles of {cfg.n} draws")
        for n in plan.notes:
            log(f"  note: {n}")
        plans.append(plan)
    write_text_atomic(out / "survey.json", json.dumps(manifest, indent=1))
    for plan in plans:
        for s in plan.sources:
            write_source(s, out / "sources" / plan.input.cluster / f"{s.name}.toml",
                         header=f"{s.name}: selected by hilens survey (criteria (i)-(vii), docs/survey.md)")
    tasks = [t for p in plans for t in p.tasks]
    log(f"simulating {len(tasks)} ensembles ({'resuming' if resume else 'fresh'})")
    rep = run_tasks(tasks, scheduler=scheduler, n_workers=n_workers, resume=True, progress=progress, desc="survey")
    reports.append(rep)
    hard = [r for r in rep.failed if not _model_cannot_hold(r.error)]
    if hard:
        log(rep.summary())
        raise HilensError(f"{len(hard)} ensemble(s) failed (listed above); run the same command again to retry "
                          f"them (finished ones are kept)")
    for r in rep.failed:  # the model cannot hold this target (no image found, outside its field): leave it out
        for plan in plans:
            if r.source in plan.coverage and r.lens_spec in plan.coverage[r.source]:
                plan.coverage[r.source].remove(r.lens_spec)
                plan.uncovered.setdefault(r.source, {})[r.lens_spec] = r.error[:200]
                plan.notes.append(f"{r.source}: left out of {lens_label(r.lens_spec)} ({r.error[:160]})")
                if not plan.coverage[r.source]:
                    plan.sources = [s for s in plan.sources if s.name != r.source]
                    plan.notes.append(f"{r.source}: no lens model holds it; not a target")
        log(f"  note: {r.label} left out: {r.error[:160]}")
    if cfg.emulators:
        n_fit = fit_survey_emulators(plans, out, log=log, progress=progress)
        log(f"emulators: {n_fit} fitted into {out / 'emulators'}")
    rows, ranking = [], {}
    preds_all: dict = {}
    for plan in plans:
        draws = _draws_of(plan, out / "ensembles" / plan.input.cluster)
        for src in plan.sources:
            err = float(src.log_mstar_image_err or 0.0)
            preds = {r: predict_flux(draws[src.name], rel, err, r) for r, rel in rels.items()}
            preds_all[src.name] = preds
            rows.append(_target_row(plan, src, preds[cfg.relation], cfg))
    rows.sort(key=lambda d: -d["flux_jyhz_median"])
    for k, row in enumerate(rows, start=1):
        row["rank"] = k
    for r in cfg.relations:
        order = sorted(preds_all, key=lambda n: -float(preds_all[n][r].flux_q[1]))
        for k, n in enumerate(order, start=1):
            ranking.setdefault(n, {})[r] = {"rank": k, "flux_jyhz_median": float(preds_all[n][r].flux_q[1]),
                                            "log_mhi": float(preds_all[n][r].log_mhi_q[1])}
    counts = []
    for plan in plans:
        for label, v in plan.selection.counts:
            counts.append({"cluster": plan.input.cluster, "step": label, "n": int(v)})
        counts.append({"cluster": plan.input.cluster, "step": "covered by at least one lens model (targets)",
                       "n": len(plan.sources)})
    paths = _write_tables(out, rows, ranking, counts, cfg, plans)
    res = SurveyResult(rows, ranking, counts, plans, paths, time.perf_counter() - t0, reports)
    paths["report"] = write_report(res, cfg, out, figures=figures)
    res.seconds = time.perf_counter() - t0
    log(f"wrote {out / 'targets.csv'} ({len(rows)} targets), {out / 'report.md'} in {res.seconds:.0f} s")
    return res


def _write_tables(out: Path, rows, ranking, counts, cfg: SurveyConfig, plans) -> dict:
    import csv

    from astropy.table import Table

    cols = list(TARGET_COLUMNS)
    extra = []
    for p in plans:
        for spec in p.input.lens_specs:
            c = f"mu_hi_median__{lens_label(spec)}"
            if c not in extra:
                extra.append(c)
    cols += extra + ["mu_cat_n_teams", "mu_cat_median", "mu_cat_min", "mu_cat_max", "mu_cat_scatter_dex"]
    paths = {}
    tmp = out / ".targets.csv.tmp"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="raise")
        w.writeheader()
        for r in rows:
            w.writerow({c: _fmt(r.get(c, float("nan"))) for c in cols})
    tmp.replace(out / "targets.csv")
    paths["targets_csv"] = out / "targets.csv"
    t = Table(rows=[[r.get(c, float("nan")) for c in cols] for r in rows] if rows else None, names=cols)
    for c, u in _UNITS.items():
        t[c].unit = u
    t.meta["relation"] = cfg.relation
    t.meta["comment"] = [f"hilens survey {__version__}: ranked by median predicted lensed HI flux under {cfg.relation}",
                         "flux_jyhz: S_HI = mu_HI M_HI / (49.7 D_L^2) (METHOD.md); hours_5sigma: MeerKAT, unresolved"]
    t.write(out / "targets.ecsv", format="ascii.ecsv", overwrite=True)
    paths["targets_ecsv"] = out / "targets.ecsv"
    with open(out / "ranking.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name"] + [f"{k}_{r}" for r in cfg.relations for k in ("rank", "flux_jyhz_median", "log_mhi")])
        for row in rows:
            rk = ranking[row["name"]]
            w.writerow([row["name"]] + [_fmt(rk[r][k]) for r in cfg.relations
                                        for k in ("rank", "flux_jyhz_median", "log_mhi")])
    paths["ranking"] = out / "ranking.csv"
    with open(out / "counts.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["cluster", "step", "n"])
        w.writeheader()
        w.writerows(counts)
    paths["counts"] = out / "counts.csv"
    return paths


def _fmt(v):
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return v
