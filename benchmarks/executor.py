"""Where the walks run: one thread, the default thread pool, and a dask.distributed cluster.

The same path table (a marble cube, index-matched, under the cube scene's lamp) traced with
``executor=`` a one-thread pool, None (a thread pool over this machine's cores) and a
``dask.distributed`` LocalCluster of 2 worker processes (what a real cluster's
``Client(...).get_executor()`` gives); each after a warm-up trace, so compile time is apart.
Reports the trace's seconds, scattering events per second (and per core), the speed-up over one
thread, and whether the tables are bit for bit the same.  The walk's own limit (the same loop
without its albedo tallies): the one-thread trace again with 4 albedo nodes instead of 48 (the
same paths: the nodes only reweight them), its time extrapolated linearly to 0 nodes.
"""

from __future__ import annotations

import concurrent.futures
import time
import warnings

import numpy as np

import bssrdf_jax as bj
import data_synth

from ._record import parse, write

FEW_NODES = 4  # the albedo grid of the tally-cost run (the smallest a table takes)

SETTINGS = {
    "smoke": {"size": 12, "spp": 8, "workers": 2},
    "quick": {"size": 32, "spp": 64, "workers": 2},
    "full": {"size": 64, "spp": 128, "workers": 2},
}


def _trace(scene, material, spp, executor, **options):
    t0 = time.perf_counter()
    table = bj.trace_paths(scene, material, spp=spp, seed=1, progress=False, executor=executor, **options)
    return table, time.perf_counter() - t0


def run(tier: str) -> dict:
    s = SETTINGS[tier]
    marble = bj.materials.get("marble")
    material = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.0)
    scene = data_synth.scenes.cube(size=s["size"])
    small = data_synth.scenes.cube(size=8)
    t0 = time.perf_counter()
    bj.trace_paths(small, material, spp=2, progress=False)  # numba compile (or its cache)
    compile_seconds = time.perf_counter() - t0
    bj.trace_paths(scene, material, spp=2, progress=False)  # the table's JAX programs at this size
    rows = {}
    with concurrent.futures.ThreadPoolExecutor(1) as one:
        reference, seconds = _trace(scene, material, s["spp"], one)
        few, _ = _trace(scene, material, s["spp"], one, n_albedos=FEW_NODES)
    rows["1 thread"] = {"seconds": seconds, "cores": 1}
    pool, seconds = _trace(scene, material, s["spp"], None)
    rows["default pool"] = {
        "seconds": seconds,
        "cores": bj.transport.default_workers(),
        "same": _same(pool, reference),
    }
    try:
        import distributed
    except ImportError:
        distributed = None
    if distributed is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with (
                distributed.LocalCluster(
                    n_workers=s["workers"], threads_per_worker=1, processes=True, dashboard_address=None
                ) as cluster,
                distributed.Client(cluster) as client,
            ):
                executor = client.get_executor()
                _trace(small, material, 2, executor)  # each worker compiles (or loads) the walker
                table, seconds = _trace(scene, material, s["spp"], executor)
        rows[f"dask LocalCluster, {s['workers']} processes"] = {
            "seconds": seconds, "cores": s["workers"], "same": _same(table, reference),
        }  # fmt: skip
    events = int(reference.stats_dict()["scattering_events"])
    nodes = int(reference.stats_dict()["n_albedos"])
    # the walks alone (the tables' spline fit after them is JAX, apart)
    one = float(reference.stats_dict()["trace_seconds"])
    few_seconds = float(few.stats_dict()["trace_seconds"])
    per_node = (one - few_seconds) / (nodes - FEW_NODES)  # the tallies' seconds per albedo node
    walk_alone = few_seconds - FEW_NODES * per_node
    limit = {
        "albedo_nodes": nodes,
        "few_nodes": FEW_NODES,
        "walk_seconds": one,
        "few_nodes_seconds": few_seconds,
        "same_paths": int(few.stats_dict()["scattering_events"]) == events,
        "walk_alone_seconds": walk_alone,
        "walk_alone_events_per_second": events / walk_alone if walk_alone > 0 else float("inf"),
        "tally_share": 1.0 - walk_alone / one,
    }
    base = rows["1 thread"]["seconds"]
    for row in rows.values():
        row["events_per_second"] = events / row["seconds"]
        row["events_per_second_per_core"] = events / row["seconds"] / row["cores"]
        row["speedup"] = base / row["seconds"]
    return {
        "compile_seconds": compile_seconds,
        "events": events,
        "nodes": len(reference.log_sigma_t),
        "pixels": int(reference.n_pixels),
        "rows": rows,
        "limit": limit,
    }


def _same(a, b) -> bool:
    return bool(
        np.array_equal(np.asarray(a.image.f), np.asarray(b.image.f))
        and np.array_equal(np.asarray(a.variance), np.asarray(b.variance))
    )


def section(record: dict) -> str:
    s, r = record["settings"], record["results"]
    lines = [
        "## Where the walks run (`benchmarks.executor`)",
        "",
        f"One path table of a {s['size']} px marble cube (index-matched, {r['pixels']} pixels, {r['nodes']} "
        f"extinction nodes, {s['spp']} spp: {r['events'] / 1e6:.1f} M scattering events) traced on each "
        f"executor after a warm-up; first trace in a fresh process (numba compile or its cache): "
        f"{r['compile_seconds']:.1f} s.",
        "",
        "| executor | seconds | M events/s | per core | speed-up over 1 thread | same table |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in r["rows"].items():
        same = "reference" if "same" not in row else ("bit for bit" if row["same"] else "**differs**")
        lines.append(
            f"| {name} | {row['seconds']:.2f} | {row['events_per_second'] / 1e6:.2f} | "
            f"{row['events_per_second_per_core'] / 1e6:.2f} | {row['speedup']:.2f} | {same} |"
        )
    if "limit" in r:
        m = r["limit"]
        lines += [
            "",
            f"The walk's own limit, one thread (walking time only): {m['walk_seconds']:.2f} s with "
            f"{m['albedo_nodes']} albedo nodes; with {m['few_nodes']} the same "
            f"paths{'' if m['same_paths'] else ' (**not** the same paths)'} "
            f"take {m['few_nodes_seconds']:.2f} s; extrapolated to no tallies, "
            f"{m['walk_alone_seconds']:.2f} s, {m['walk_alone_events_per_second'] / 1e6:.2f} M events/s per core: "
            f"the tallies (each event's next-event connection added to every albedo node) are "
            f"{100 * m['tally_share']:.0f}% of the one-thread time.",
        ]
    return "\n".join(lines)


def main(argv=None):
    args = parse(__doc__, argv)
    started = time.perf_counter()
    return write("executor", args.tier, SETTINGS[args.tier], run(args.tier), args.out, started)


if __name__ == "__main__":
    main()
