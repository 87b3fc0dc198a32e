"""Benchmark scripts produce their documented files (tiny configurations, not timed)."""
import importlib.util
import json
import os

from mpi4py import MPI

HERE = os.path.dirname(os.path.abspath(__file__))


def load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(HERE, "..", "benchmarks", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_efg_cost_writes_its_report(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("efg_cost")) if MPI.COMM_WORLD.rank == 0 else None
    out = MPI.COMM_WORLD.bcast(out)
    results = load("efg_cost").main(["--out", out, "--steps", "1", "--cells", "4"])
    assert [r["method"] for r in results] == ["fe", "efg", "efg", "efg"]
    assert [r["quadrature_degree"] for r in results[1:]] == [2, 4, 6]
    for r in results:
        assert r["newton_iterations"] > 0 and r["ms_per_iteration"] > 0
        assert abs(r["load_vs_fe"] - 1.0) < 0.1
    # Full EFG spends time in its kernels and shape functions; FE does not.
    assert results[0]["efg_kernels_ms_per_iteration"] == 0.0
    assert all(r["efg_kernels_ms_per_iteration"] > 0 for r in results[1:])
    if MPI.COMM_WORLD.rank == 0:
        with open(os.path.join(out, "efg_cost.json")) as f:
            assert len(json.load(f)) == 4


def test_cost_vs_efg_writes_its_report(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("cost")) if MPI.COMM_WORLD.rank == 0 else None
    out = MPI.COMM_WORLD.bcast(out)
    report = load("cost_vs_efg").main(["--out", out, "--scenes", "extrusion", "--stroke", "0.18"])
    r = report["extrusion"]
    assert r["ratio"] == r["efg_wall_s"] / r["adaptive_wall_s"] and r["ratio"] > 1.0
    assert r["efg"]["final_stroke_mm"] == r["adaptive"]["final_stroke_mm"] == 0.18
    assert r["paper_ratio"] == 1059.8 / 163.6
    if MPI.COMM_WORLD.rank == 0:
        with open(os.path.join(out, "cost_vs_efg.json")) as f:
            assert set(json.load(f)) == {"extrusion"}
