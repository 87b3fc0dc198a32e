"""Result files of a forming run: load-stroke CSV and plot, JSON summary.

Only rank 0 writes; every function is safe to call on all ranks.
"""
from __future__ import annotations

import csv
import json
import os

import numpy as np

__all__ = ["write_load_stroke", "write_summary", "plot_load_stroke"]


def _root(comm):
    return comm is None or comm.rank == 0


def write_load_stroke(path, strokes, loads, comm=None):
    """Write ``stroke_mm,load`` rows (load in N per mm depth, or N)."""
    if not _root(comm):
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["stroke_mm", "load"])
        for s, load in zip(strokes, loads):
            writer.writerow([repr(float(s)), repr(float(load))])


def write_summary(path, summary: dict, comm=None):
    """Write a JSON summary (numbers, strings, lists)."""
    if not _root(comm):
        return
    with open(path, "w") as f:
        json.dump(summary, f, indent=2, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else float(o))


def plot_load_stroke(path, strokes, loads, label, unit, reference=None, comm=None):
    """Load-stroke PNG; ``reference`` = (strokes, loads, label) for a comparison curve."""
    if not _root(comm):
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(strokes, loads, "-o", ms=2, label=label)
    if reference is not None:
        ax.plot(reference[0], reference[1], "--", label=reference[2])
    ax.set_xlabel("stroke (mm)")
    ax.set_ylabel(f"load ({unit})")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
