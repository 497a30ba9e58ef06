"""Parameter sweeps: the steady branch (with stability and folds) for each value of any
config key, in parallel.

Local cores by default (a process pool). For sweeps larger than one machine, Dask's
distributed scheduler: `--dask tcp://host:8786` sends the branches to an existing cluster,
`--dask local` starts a LocalCluster here (what the tests use). Dask over Ray: it is a
plain Python dependency with a scheduler one starts with `dask scheduler` / `dask worker`,
its futures map one-to-one onto "one branch per parameter value", and nothing here needs
Ray's actors or object store.
"""
from __future__ import annotations

import os
from dataclasses import asdict

from rigd.config import TwinConfig, apply_override, validate
from rigd.twin.steady import parallel_map


def _branch_job(args) -> dict:
    cfg_dict, key, value, omega_start, omega_stop = args
    from rigd.twin.branch import trace_branch
    data = apply_override(cfg_dict, f"{key}={value!r}")
    cfg = validate(data, f"--param {key}={value}", TwinConfig)
    points, folds = trace_branch(cfg, omega_start, omega_stop)
    return {"value": value, "points": [asdict(p) for p in points], "folds": folds}


def sweep(cfg: TwinConfig, key: str, values: list[float], omega_start: float, omega_stop: float,
          workers: int | None = None, dask: str | None = None) -> list[dict]:
    base = cfg.model_dump()
    from rigd.twin.branch import check_steady
    for v in values:                                   # every value validated before any work
        check_steady(validate(apply_override(base, f"{key}={v!r}"), f"--param {key}={v}", TwinConfig))
    jobs = [(base, key, float(v), omega_start, omega_stop) for v in values]
    if dask:
        from distributed import Client, LocalCluster
        if dask == "local":
            # host: loopback said, not left to distributed's default (scheduler and workers)
            with LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, host="127.0.0.1",
                              processes=True, dashboard_address=None) as cluster, Client(cluster) as client:
                return client.gather(client.map(_branch_job, jobs, pure=False))
        with Client(dask) as client:
            return client.gather(client.map(_branch_job, jobs, pure=False))
    return parallel_map(_branch_job, jobs, workers, desc=f"sweep {key}")


def write_png(results: list[dict], key: str, path) -> None:
    from rigd.plots.style import figure, plot_branch, pyplot, save
    colors = pyplot().rcParams["axes.prop_cycle"].by_key()["color"]
    with figure(2, size=(12, 4.5), title=f"steady whirl against {key} (dashed: unstable)") as (fig, (ax1, ax2)):
        for i, r in enumerate(results):
            color = colors[i % len(colors)]
            for ax, field in ((ax1, "tip_radius_m"), (ax2, "verticality_m")):
                plot_branch(ax, r["points"], field, color, f"{key} = {r['value']:g}" if ax is ax1 else None)
        ax1.set_xlabel("arm speed (rad/s)"), ax1.set_ylabel("tip radius (m)")
        ax2.set_xlabel("arm speed (rad/s)"), ax2.set_ylabel("verticality (m)")
        ax1.legend()
        save(fig, path)


def write_rerun(results: list[dict], key: str, path) -> None:
    import numpy as np
    import rerun as rr
    rec = rr.RecordingStream("rigd-sweep")
    rec.save(str(path))
    for r in results:
        for field in ("tip_radius_m", "verticality_m"):
            pts = np.array([[p["omega_rad_s"], p[field]] for p in r["points"]])
            rec.log(f"/sweep/{field}/{key}={r['value']:g}", rr.LineStrips2D([pts]), static=True)
    rec.flush()
    rec.disconnect()
