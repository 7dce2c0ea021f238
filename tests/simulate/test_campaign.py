"""Campaigns: task planning, failures reported per task, resume, a SIGKILLed campaign resumed to the
same files as an uninterrupted run, and the Dask LocalCluster path."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from hilens_infer.simulate import campaign as C
from hilens_infer.errors import InputError
from hilens_infer.raytrace import GridSettings
from hilens_infer.simulate import SimulationConfig, find_chunks, open_ensemble
from hilens_infer.sources import Source, write_source

REPO = Path(__file__).resolve().parents[2]
SIS_A = "sis:theta_e=20,ra=39.97134,dec=-1.58226,z=0.375"
SIS_B = "sis:theta_e=15,ra=39.97134,dec=-1.58226,z=0.375"
FAST = GridSettings(pixel_arcsec=0.4, search_half_size_arcsec=50, min_pixels_per_rd=0.5)
CFG = SimulationConfig(n=8, chunk=4, prior="uniform:8,8.5", settings=FAST, seed=11)


def _sources(tmp_path, n=2, bad=False):
    out = []
    for i in range(n):
        s = Source(name=f"src{i}", z=1.0 + 0.1 * i, ra_deg=39.97134 + (10 + 5 * i) / 3600, dec_deg=-1.58226 + 25 / 3600)
        out.append(write_source(s, tmp_path / f"src{i}.toml"))
    if bad:  # in front of the lens: its tasks must fail, alone
        out.append(write_source(Source(name="foreground", z=0.2, ra_deg=39.97, dec_deg=-1.58),
                                tmp_path / "foreground.toml"))
    return out


def test_plan_has_one_task_per_source_model_and_realisation(tmp_path):
    srcs = _sources(tmp_path, 3)
    assert len(C.plan_campaign(srcs, [SIS_A, SIS_B], CFG, tmp_path)) == 6
    tasks = C.plan_campaign(srcs, [SIS_A], SimulationConfig(n=8, realisations=4), tmp_path)
    assert len(tasks) == 12 and {t.slots for t in tasks} == {(0,), (1,), (2,), (3,)}
    with pytest.raises(InputError, match="unique"):
        C.plan_campaign([srcs[0], srcs[0]], [SIS_A], CFG, tmp_path)
    with pytest.raises(InputError, match="at least one lens"):
        C.plan_campaign(srcs, [], CFG, tmp_path)


def test_sync_campaign_failures_and_resume(tmp_path):
    srcs = _sources(tmp_path, 2, bad=True)
    out = tmp_path / "out"
    seen = []
    rep = C.run_campaign(srcs, [SIS_A, SIS_B], CFG, out, scheduler="sync", progress=False, on_result=seen.append)
    assert len(seen) == 6 and rep.n_ok == 4 and rep.n_failed == 2
    for r in rep.failed:  # reported with source and lens model; the others ran
        assert r.source == "foreground" and "larger than the lens redshift" in r.error
        assert "foreground x sis:theta_e=" in rep.summary()
    groups = find_chunks(out)
    assert len(groups) == 4 and all(len(v) == 2 for v in groups.values())
    for paths in groups.values():
        ds = open_ensemble(paths)
        assert sorted(ds["draw"].values) == list(range(8))
    with pytest.raises(InputError, match="--resume"):
        C.run_campaign(srcs[:2], [SIS_A], CFG, out, scheduler="sync", progress=False)
    again = C.run_campaign(srcs[:2], [SIS_A, SIS_B], CFG, out, scheduler="sync", progress=False, resume=True)
    assert again.results == [] and len(again.skipped_tasks) == 4


def _cli(srcs, out, extra=()):
    return [sys.executable, "-m", "hilens_infer", "campaign", *map(str, srcs), "--lens", SIS_A, "--n", "12",
            "--chunk", "2", "--prior", "uniform:8,8.5", "--pixel", "0.4", "--seed", "5",
            "--out", str(out), "--scheduler", "sync", "--no-progress", *extra]


@pytest.mark.slow
def test_sigkill_then_resume_equals_an_uninterrupted_run(tmp_path):
    srcs = _sources(tmp_path, 3)
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    subprocess.run(_cli(srcs, ref), check=True, env=env, capture_output=True, timeout=600)
    n_total = len(list(ref.glob("*.nc")))
    assert n_total == 3 * 6
    proc = subprocess.Popen(_cli(srcs, killed), env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not list(killed.glob("*.nc")):
        assert proc.poll() is None, "the campaign ended before any chunk file appeared"
        assert time.time() - t0 < 300
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    n_done = len(list(killed.glob("*.nc")))
    assert 0 < n_done < n_total, "the kill came too late to interrupt the campaign"
    res = subprocess.run(_cli(srcs, killed, ["--resume"]), env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "already finished" in res.stdout
    names = sorted(p.name for p in killed.glob("*.nc"))
    assert names == sorted(p.name for p in ref.glob("*.nc"))
    assert not [p for p in killed.iterdir() if p.name.startswith(".")]  # no temporary files left
    for name in names:  # same numbers and metadata as the uninterrupted run
        xr.testing.assert_identical(xr.load_dataset(killed / name), xr.load_dataset(ref / name))
    for paths in find_chunks(killed).values():  # no draw lost or duplicated
        assert sorted(open_ensemble(paths)["draw"].values) == list(range(12))


@pytest.mark.slow
def test_local_cluster_workers_get_their_environment():
    # malloc settings only act when set before the worker process starts (Dask's pre-spawn environment)
    import os

    from distributed import Client

    def seen():
        # /proc/self/environ is the environment the process was started with (what glibc read)
        with open("/proc/self/environ", "rb") as fh:
            start = dict(e.decode().split("=", 1) for e in fh.read().split(b"\0") if b"=" in e)
        return ({k: os.environ.get(k) for k in C.WORKER_ENV}, {k: start.get(k) for k in C.WORKER_MALLOC_ENV})

    with C.local_cluster(1) as cl, Client(cl) as client:
        got = list(client.run(seen).values())
    assert got == [(C.WORKER_ENV, C.WORKER_MALLOC_ENV)]


@pytest.mark.slow
def test_local_cluster_matches_sync(tmp_path):
    srcs = _sources(tmp_path, 2)
    rep = C.run_campaign(srcs, [SIS_A], CFG, tmp_path / "dask", n_workers=2, progress=False)
    assert rep.n_ok == 2 and rep.n_failed == 0
    # an existing scheduler, by address (one task fails there too, without stopping the other)
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        bad = _sources(tmp_path, 1, bad=True)
        rep2 = C.run_campaign(bad, [SIS_B], CFG, tmp_path / "addr", scheduler=cl.scheduler_address, progress=False)
    assert rep2.n_ok == 1 and rep2.n_failed == 1 and rep2.failed[0].source == "foreground"
    C.run_campaign(srcs, [SIS_A], CFG, tmp_path / "sync", scheduler="sync", progress=False)
    a = sorted((tmp_path / "dask").glob("*.nc"))
    b = sorted((tmp_path / "sync").glob("*.nc"))
    assert [p.name for p in a] == [p.name for p in b] and len(a) == 4
    for p, q in zip(a, b):
        da, db = xr.load_dataset(p), xr.load_dataset(q)
        for v in ("log_mhi", "r_c", "inc_deg", "pa_deg"):
            assert np.array_equal(da[v].values, db[v].values)
        # one XLA thread per worker versus all cores here: same draws, magnifications equal to rounding
        np.testing.assert_allclose(da["mu"].values, db["mu"].values, rtol=1e-12)
