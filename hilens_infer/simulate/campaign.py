"""Campaigns: many sources x many lens models (x MCMC realisations) as independent Dask tasks.

Each task simulates one (source, lens model[, realisation]) ensemble with
:func:`hilens_infer.simulate.simulate_to_dir` and writes its own chunk files (atomically), so

* tasks share nothing but the output folder (their file names differ);
* a killed campaign resumes with ``resume=True``: finished tasks (every chunk file present and
  valid) are skipped before submission, and inside a task finished chunks are skipped;
* a failing task is reported with its source and lens model and does not stop the others.

Schedulers: ``None`` / ``"local"`` starts a :class:`distributed.LocalCluster` (processes,
``n_workers`` = CPU cores, one thread each, JAX/XLA limited to one thread per worker, freed memory
kept by malloc for the next task: :func:`local_cluster`);
``"sync"`` runs the tasks one after the other in this process (debugging, tests); any other string
is the address of a running Dask scheduler (``tcp://host:8786``). Lens models are loaded once per
worker process and reused by its tasks (:func:`hilens_infer.simulate.load_lens_cached`).
"""
from __future__ import annotations

import os
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from .. import jaxcache
from ..errors import InputError
from ..sources import Source, load_source
from .chunk import config_hash
from .config import SimulationConfig, chunk_plan
from .driver import simulate_to_dir
from .files import chunk_is_valid, chunk_path
from .lenses import lens_label, resolve_realisations

__all__ = ["CampaignTask", "TaskResult", "CampaignReport", "plan_campaign", "run_task", "task_is_done",
           "run_campaign", "run_tasks", "local_cluster", "WORKER_ENV", "WORKER_MALLOC_ENV"]

#: environment of LocalCluster workers: one compute thread each (n_workers = cores), level grids traced in the
#: worker's thread, and no grid store: a campaign traces each (source, model) once and keeps its chunk files
#: (resumable), so storing ~45 MB of rays per ensemble would only churn the store's cap
WORKER_ENV = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
              "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "JAX_PLATFORMS": "cpu", "HILENS_GRID_THREADS": "1", "HILENS_GRID_CACHE": "0"}
#: glibc malloc settings of LocalCluster workers, set before they are spawned (Dask's
#: ``distributed.nanny.pre-spawn-environ``; Dask's own default trims freed memory at 64 KiB): large arrays
#: come from the heap and freed memory is kept for the next task instead of being returned to the OS and
#: faulted in again. A grid's arrays (tens of MB each) are otherwise mmap-ed afresh every time; measured on
#: this VM, the Great Arc ensemble took 1.6-3.2 cpu-s in a row without this and 1.42-1.50 with it. A worker
#: then keeps its peak memory (~1-2 GB for the largest ensembles).
WORKER_MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(1 << 40)}


@dataclass(frozen=True)
class CampaignTask:
    """One unit of work: ``source`` behind ``lens_spec`` (``z_lens`` for analytic specs and maps), the
    realisation ``slots`` it covers (None: all), the ``config`` and the ``out_dir``."""

    source: Source
    lens_spec: str
    config: SimulationConfig
    out_dir: str
    z_lens: float | None = None
    slots: tuple | None = None
    resume: bool = False

    @property
    def label(self) -> str:
        """``source x lens model [realisation slots]`` for reports."""
        s = f"{self.source.name} x {lens_label(self.lens_spec)}"
        if self.slots is not None:
            s += f" [realisation slot {','.join(str(v) for v in self.slots)}]"
        return s


@dataclass
class TaskResult:
    """Outcome of one task: ``ok``, chunk indices ``computed`` / ``skipped``, ``paths``, ``error`` and
    ``traceback`` when it failed, ``timings`` (see :class:`~hilens_infer.simulate.SimulateResult`), ``seconds``."""

    label: str
    source: str
    lens_spec: str
    ok: bool
    computed: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    paths: list = field(default_factory=list)
    error: str = ""
    traceback: str = ""
    timings: dict = field(default_factory=dict)
    seconds: float = 0.0


@dataclass
class CampaignReport:
    """All task results, with ``n_ok``, ``n_failed``, ``n_skipped`` (tasks already done) and ``seconds``."""

    results: list
    skipped_tasks: list
    seconds: float

    @property
    def failed(self) -> list:
        """Failed :class:`TaskResult` objects."""
        return [r for r in self.results if not r.ok]

    @property
    def n_ok(self) -> int:
        return sum(1 for r in self.results if r.ok)

    @property
    def n_failed(self) -> int:
        return len(self.failed)

    def summary(self) -> str:
        """A few lines: counts, then one line per failure naming source and lens model."""
        lines = [f"{len(self.results) + len(self.skipped_tasks)} tasks: {self.n_ok} done now, "
                 f"{len(self.skipped_tasks)} already finished, {self.n_failed} failed ({self.seconds:.1f} s)"]
        for r in self.failed:
            lines.append(f"FAILED {r.label}: {r.error}")
        return "\n".join(lines)


def plan_campaign(sources: Sequence, lens_specs: Sequence[str], config: SimulationConfig, out_dir,
                  z_lens: float | None = None, resume: bool = False) -> list[CampaignTask]:
    """The tasks of a campaign: every source x every lens model; with ``config.realisations`` one task
    per (source, lens model, realisation slot) so that realisations spread over workers."""
    srcs = [load_source(s) for s in sources]
    if not srcs:
        raise InputError("a campaign needs at least one source")
    if not lens_specs:
        raise InputError("a campaign needs at least one lens model (--lens)")
    names = [s.name for s in srcs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"source names must be unique in a campaign: {', '.join(dup)} repeated")
    tasks = []
    for spec in lens_specs:
        n_slots = int(config.realisations) if config.realisations else 0
        for s in srcs:
            if n_slots > 1:
                for slot in range(n_slots):
                    tasks.append(CampaignTask(s, str(spec), config, str(out_dir), z_lens, (slot,), resume))
            else:
                tasks.append(CampaignTask(s, str(spec), config, str(out_dir), z_lens, None, resume))
    return tasks


def task_is_done(task: CampaignTask) -> bool:
    """True when every chunk file of ``task`` exists and is valid (checked without ray tracing).

    Needs the realisation list of a Lenstool model when realisations are used (loads the model).
    A file from another configuration raises :class:`InputError` (see :func:`simulate.chunk_is_valid`).
    """
    cfg = task.config
    reals = resolve_realisations(task.lens_spec, task.z_lens, cfg) if cfg.realisations else None
    plan = chunk_plan(cfg.n, cfg.chunk, reals)
    chash = config_hash(task.source, task.lens_spec, task.z_lens, cfg, reals)
    for s in plan:
        if task.slots is not None and s.slot not in task.slots:
            continue
        if not chunk_is_valid(chunk_path(task.out_dir, task.source.name, task.lens_spec, s.index), chash, s):
            return False
    return True


def run_task(task: CampaignTask) -> TaskResult:
    """Run one task (in a worker); never raises: failures come back as ``ok=False`` with the error."""
    t0 = time.perf_counter()
    jaxcache.enable()  # the worker's compilation cache, once per process
    try:
        res = simulate_to_dir(task.source, task.lens_spec, task.config, task.out_dir, z_lens=task.z_lens,
                              resume=task.resume, slots=task.slots)
        return TaskResult(task.label, task.source.name, task.lens_spec, True, res.computed, res.skipped,
                          [str(p) for p in res.paths], timings=res.timings, seconds=time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001 - reported per task, the campaign goes on
        return TaskResult(task.label, task.source.name, task.lens_spec, False,
                          error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(),
                          seconds=time.perf_counter() - t0)


def _existing_chunks(tasks) -> list:
    out = []
    for t in tasks:
        stem = f"{t.source.name}__"
        for p in Path(t.out_dir).glob(f"{stem}*.nc") if Path(t.out_dir).is_dir() else []:
            out.append(p)
    return sorted(set(out))


def run_campaign(sources: Sequence, lens_specs: Sequence[str], config: SimulationConfig, out_dir, *,
                 z_lens: float | None = None, scheduler: str | None = None, n_workers: int | None = None,
                 resume: bool = False, progress: bool = True,
                 on_result: Callable[[TaskResult], None] | None = None) -> CampaignReport:
    """Run a campaign (module docstring) and return its :class:`CampaignReport`.

    ``scheduler``: None/"local" (LocalCluster, ``n_workers`` default = CPU cores), "sync", or an
    address. ``resume``: skip finished tasks and chunks; without it, chunk files already in
    ``out_dir`` for these sources are an error (nothing is overwritten). ``progress``: a tqdm bar
    over tasks. ``on_result``: called with each :class:`TaskResult` as it arrives.
    """
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    tasks = plan_campaign(sources, lens_specs, config, out_dir, z_lens, resume)
    return run_tasks(tasks, scheduler=scheduler, n_workers=n_workers, resume=resume, progress=progress,
                     on_result=on_result)


def run_tasks(tasks: Sequence[CampaignTask], *, scheduler: str | None = None, n_workers: int | None = None,
              resume: bool = False, progress: bool = True, desc: str = "campaign",
              on_result: Callable[[TaskResult], None] | None = None) -> CampaignReport:
    """Run planned :class:`CampaignTask` objects (each with its own source, lens model, configuration and
    folder) as :func:`run_campaign` does: finished tasks skipped with ``resume``, else existing chunk files of
    these sources are an error; ``desc`` labels the progress bar. Returns a :class:`CampaignReport`."""
    t0 = time.perf_counter()
    tasks = list(tasks)
    for d in sorted({t.out_dir for t in tasks}):
        Path(d).mkdir(parents=True, exist_ok=True)
    skipped: list = []
    if resume:
        todo = []
        for t in tasks:
            (skipped if task_is_done(t) else todo).append(t)
    else:
        existing = _existing_chunks(tasks)
        if existing:
            raise InputError(f"{len(existing)} chunk file(s) of these sources already in {tasks[0].out_dir} (e.g. "
                             f"{existing[0].name}): pass --resume to continue, or choose another --out")
        todo = tasks
    for d in sorted({t.out_dir for t in tasks}):
        for p in Path(d).glob(".*.tmp"):  # leftovers of killed writers (never valid files)
            try:
                p.unlink()
            except OSError:
                pass
    results: list = []

    def record(r: TaskResult):
        results.append(r)
        if on_result is not None:
            on_result(r)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), initial=len(skipped), desc=desc, unit="task")
    try:
        if scheduler == "sync":
            for t in todo:
                record(run_task(t))
                if bar is not None:
                    bar.update(1)
        elif todo:
            _run_dask(todo, scheduler, n_workers, record, bar)
    finally:
        if bar is not None:
            bar.close()
    return CampaignReport(results, skipped, time.perf_counter() - t0)


def local_cluster(n_workers: int | None = None):
    """A :class:`distributed.LocalCluster` of campaign workers: ``n_workers`` processes (default: CPU cores) of
    one thread each, with :data:`WORKER_ENV` and, set before they are spawned, :data:`WORKER_MALLOC_ENV`."""
    import dask
    from distributed import LocalCluster

    n = int(n_workers or os.cpu_count() or 1)
    pre = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **WORKER_MALLOC_ENV}
    with dask.config.set({"distributed.nanny.pre-spawn-environ": pre}):
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                            env=dict(WORKER_ENV))


def _run_dask(todo, scheduler, n_workers, record, bar) -> None:
    from distributed import Client, as_completed

    cluster = None
    if scheduler in (None, "", "local"):
        cluster = local_cluster(n_workers)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        run_id = uuid.uuid4().hex[:8]
        futs = {client.submit(run_task, t, pure=False, key=f"hilens-{run_id}-{i}"): t for i, t in enumerate(todo)}
        for fut in as_completed(futs):
            t = futs[fut]
            try:
                r = fut.result()
            except Exception as exc:  # noqa: BLE001 - a worker died (KilledWorker) or the task could not run
                r = TaskResult(t.label, t.source.name, t.lens_spec, False, error=f"{type(exc).__name__}: {exc}")
            record(r)
            if bar is not None:
                bar.update(1)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
