"""Every benchmark script runs end to end at its smallest case (so none breaks unseen), and its
figures are sane against independent expectations."""

import json

import numpy as np
import pytest


@pytest.mark.slow
def test_benchmarks_smoke_tier(tmp_path):
    pytest.importorskip("mitsuba")
    from benchmarks.__main__ import NAMES, main, report

    main(["--smoke", "--out", str(tmp_path)])
    records = {name: json.loads((tmp_path / f"{name}_smoke.json").read_text()) for name in NAMES}
    for record in records.values():
        assert record["tier"] == "smoke" and record["commit"] and record["settings"]
    # the exact rung's table against an independent walk of the same scene (another seed): the
    # same transport, so the mean radiance agrees to the walks' noise (a few % at 16 spp)
    exact = records["render"]["results"]["models"]["own-shape"]["mean_ratio"]
    np.testing.assert_allclose(exact, 1.0, atol=0.1)
    # the walk under an area light / environment map against Mitsuba 3 (12 px, 32 spp: through a
    # dielectric few paths find a lamp, so the ratio's own error is 10-60%): within 4 of it
    for name, row in records["lights"]["results"]["forward"].items():
        ratio, std = np.asarray(row["mean_ratio"]), np.asarray(row["mean_ratio_std"])
        assert np.all(np.abs(ratio - 1) < 4 * std + 0.02), (name, ratio, std)
    # through a dielectric the connections estimate a lamp's or a map's image with less noise per
    # path than the escaping paths alone (issue 57 measured 7-40x at 32 px); a point light has one
    for name, row in records["connections"]["results"]["noise"].items():
        assert row["connected_relative_std"] > 0, name
        if row["variance_ratio"] is not None:
            assert min(row["variance_ratio"]) > 1, (name, row["variance_ratio"])
    # the default profile model's own target, fitted on that rung
    assert records["fit"]["results"]["profile_cube"]["rung"] == "tabulated"
    # auto tries the cheapest rung first and ends on one it tried, and a forced rung is the one fitted
    rows = records["choice"]["results"]["skin1_cube_20mm"]["rows"]
    assert (
        rows["auto"]["rungs_tried"][0] == "tabulated" and rows["auto"]["rung"] in rows["auto"]["rungs_tried"]
    )
    assert rows["tabulated"]["rung"] == "tabulated" and rows["own-shape"]["rung"] == "own-shape"
    assert records["demo"]["results"]["warm_seconds"] > 0
    # the default pool and a dask cluster trace the one-thread table bit for bit
    rows = records["executor"]["results"]["rows"]
    assert all(row["same"] for name, row in rows.items() if name != "1 thread") and len(rows) == 3
    doc = report("smoke", tmp_path, tmp_path / "benchmarks.md")
    text = doc.read_text()
    assert all(f"benchmarks.{name}" in text for name in NAMES) and "not run" not in text
