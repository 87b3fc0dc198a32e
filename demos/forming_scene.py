"""Shared driver of the forging and extrusion scenes (demo_forging.py, demo_extrusion.py).

Runs a scene with ``--method {adaptive,fe,efg}`` and writes the outputs every
scene shares: ``load_stroke.csv``, ``summary.json`` (the upsetting demo's keys
plus ``conversions``, ``refinements`` and ``stopped_by``), snapshot and contour PNGs at the
snapshot strokes, and a ParaView time series. ``fe`` runs until the mesh fails
(an inverted cell, a quality beyond the hard limits, or a diverging Newton
solve) and reports where it stopped, as a plain FE code without remeshing
would; ``adaptive`` converts distorted regions on the fly; ``efg`` is the
full-meshless baseline on the same nodes.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from mpi4py import MPI

import dolfinx_efg as de
from dolfinx_efg import output
from dolfinx_efg.adaptive import AdaptiveConversion
from dolfinx_efg.quality import ConversionCriteria, aspect_ratio, interior_angles, inverted_cells
from dolfinx_efg.refinement import RefinementCriteria

METHODS = ("adaptive", "fe", "efg")
#: Beyond these a quadrilateral is useless for FE: the fe method stops there.
HARD_MIN_ANGLE, HARD_MAX_ANGLE, HARD_MAX_ASPECT = 5.0, 175.0, 20.0


def add_common_arguments(parser, stroke, step, friction=0.3):
    parser.add_argument("--method", default="adaptive", help="adaptive, fe or efg")
    parser.add_argument("--out", required=False, default=None, help="output directory")
    parser.add_argument("--friction", type=float, default=friction, help="shear friction factor m on all tools")
    parser.add_argument("--stroke", type=float, default=stroke, help="total die stroke (mm)")
    parser.add_argument("--step", type=float, default=step, help="die stroke per step (mm)")
    parser.add_argument("--alpha-scale", type=float, default=de.DEFAULT_ALPHA_SCALE)
    parser.add_argument("--quadrature-degree", type=int, default=de.DEFAULT_EFG_QUADRATURE_DEGREE)
    parser.add_argument("--min-angle", type=float, default=30.0, help="conversion limit (deg)")
    parser.add_argument("--max-angle", type=float, default=150.0, help="conversion limit (deg)")
    parser.add_argument("--max-aspect", type=float, default=3.5, help="conversion limit")
    parser.add_argument("--max-interference", type=float, default=0.05,
                        help="conversion limit: die interference / original edge length")
    parser.add_argument("--refine-interference", type=float, default=0.05,
                        help="boundary node refinement: split an EFG boundary segment near a die whose die "
                             "interference / original length exceeds this (inf: never)")
    parser.add_argument("--refine-length", type=float, default=1.5,
                        help="boundary node refinement: split an EFG boundary segment near a die longer than "
                             "this times the initial boundary edge length (inf: never)")
    parser.add_argument("--max-boxes", type=int, default=2,
                        help="most bounding boxes per conversion event (2: the paper's 3 x 3 rule; more "
                             "applies the rule again inside each box)")
    parser.add_argument("--box-margin", type=float, default=0.0,
                        help="widen each conversion box by this many cell sizes (0: the paper's boxes)")
    parser.add_argument("--refine", action="store_true",
                        help="switch boundary node refinement on (off by default: forging takes about 2x "
                             "the wall time with it)")
    parser.add_argument("--no-refine", action="store_true", help="boundary node refinement off (the default)")
    parser.add_argument("--densify", type=int, default=0, metavar="N",
                        help="an event converting at most N cells also gets EFG nodes at the edge midpoints "
                             "and centres of its cells (0: vertices only, the paper's rule; 8: adaptive forging "
                             "within 3.1 %% of fe at about 4.5x the wall time)")
    parser.add_argument("--zone-end-release", action="store_true",
                        help="release test of meshless nodes at the ends of a contact zone on their own force "
                             "(SolverSettings.zone_end_release; off by default)")
    parser.add_argument("--no-output-files", action="store_true", help="skip PNGs and the time series")
    parser.add_argument("--quiet", action="store_true")


def check_common_arguments(parser, args):
    if args.method not in METHODS:
        parser.error(f"--method must be one of {', '.join(METHODS)}, got {args.method!r}")
    if not (0.0 <= args.friction <= 1.0):
        parser.error(f"--friction must be in [0, 1], got {args.friction}")
    if not (args.stroke > 0.0 and 0.0 < args.step <= args.stroke):
        parser.error("--stroke must be > 0 and --step in (0, stroke]")
    try:
        args.criteria = ConversionCriteria(args.min_angle, args.max_angle, args.max_aspect, args.max_interference)
    except ValueError as error:
        parser.error(f"conversion limits: {error}")
    if not (np.isfinite(args.box_margin) and args.box_margin >= 0.0):
        parser.error(f"--box-margin must be >= 0 (cell sizes), got {args.box_margin}")
    if args.max_boxes < 1:
        parser.error(f"--max-boxes must be >= 1, got {args.max_boxes}")
    if args.densify < 0:
        parser.error(f"--densify must be >= 0 (cells), got {args.densify}")
    args.refinement = None
    if args.refine and args.no_refine:
        parser.error("--refine and --no-refine contradict each other")
    try:      # checked even when refinement is off: a bad limit is a mistake either way
        criteria = RefinementCriteria(max_interference=args.refine_interference, max_length_ratio=args.refine_length)
    except ValueError as error:
        parser.error(f"refinement limits: {error}")
    if args.refine:
        args.refinement = criteria
    # Both act on the EFG zone that conversion events make: refuse them where no event runs
    # instead of ignoring them (full EFG runs on the billet's own nodes, the baseline).
    if args.method != "adaptive" and (args.refine or args.densify):
        parser.error(f"--refine and --densify act on the EFG zone of --method adaptive; "
                     f"not with --method {args.method}")


def mesh_failure(solver):
    """Why the FE mesh can no longer be used (None if it can)."""
    disc = solver.disc
    if not disc.has_fe:
        return None
    fe = disc.fe
    cells = fe.cells[: fe.n_cells_owned]
    x = fe.coordinates()
    angles = interior_angles(x, cells)
    bad = np.array([int(np.count_nonzero(inverted_cells(x, cells))),
                    int(np.count_nonzero((angles.min(axis=1) < HARD_MIN_ANGLE) | (angles.max(axis=1) > HARD_MAX_ANGLE)
                                         | (aspect_ratio(x, cells) > HARD_MAX_ASPECT)))])
    bad = solver.comm.allreduce(bad, op=MPI.SUM)
    if bad[0]:
        return f"{bad[0]} inverted FE cell(s)"
    if bad[1]:
        return f"{bad[1]} FE cell(s) beyond the hard quality limits"
    return None


def run_scene(name, args, solver, snapshots, extra_summary=None, after_step=None):
    """Advance to ``args.stroke`` with snapshots; returns (summary, strokes, loads)."""
    comm = solver.comm
    start = time.perf_counter()
    volume_initial = solver.volume()
    monitor = AdaptiveConversion(solver, args.criteria, args.alpha_scale, args.quadrature_degree,
                                 getattr(args, "refinement", None), max_boxes=getattr(args, "max_boxes", 2),
                                 box_margin=getattr(args, "box_margin", 0.0),
                                 densify_max_cells=getattr(args, "densify", 0)) \
        if args.method == "adaptive" else None
    series = None
    write_files = args.out is not None and not args.no_output_files
    if write_files:
        series = output.TimeSeries(args.out, name, comm)
    speed = np.linalg.norm(solver.reference_die.velocity)
    targets = sorted(set([s for s in snapshots if s < args.stroke] + [args.stroke]))
    progress = None
    if comm.rank == 0 and not args.quiet:
        from tqdm import tqdm
        progress = tqdm(total=args.stroke, desc=name, leave=False, file=sys.stderr,
                        bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} mm [{elapsed}<{remaining}{postfix}]")
    stopped_by = None
    solver.check_die_reaches(solver.reference_die, args.stroke)
    for target in targets:
        while solver.stroke() < target - 1e-9:
            try:
                record = solver.advance(min(args.step, target - solver.stroke()) / speed)
            except de.NewtonDivergedError as error:
                stopped_by = f"Newton failure: {error}"
                break
            if progress is not None:
                progress.update(solver.stroke() - progress.n)
                progress.set_postfix(stroke=f"{solver.stroke():.2f}", newton=record.iterations)
            if monitor is not None:
                event, refinement = monitor.after_step()
                if event and comm.rank == 0 and not args.quiet:
                    print(f"conversion at {event['stroke_mm']:.3f} mm: {event['cells_converted']} cells, "
                          f"{event['efg_nodes']} EFG nodes, {event['interface_cells']} interface cells",
                          file=sys.stderr)
                if refinement and comm.rank == 0 and not args.quiet:
                    print(f"refinement at {refinement['stroke_mm']:.3f} mm: {refinement['nodes_inserted']} nodes "
                          f"inserted ({refinement['by_interference']} by interference, {refinement['by_length']} "
                          f"by length), {refinement['efg_nodes']} EFG nodes", file=sys.stderr)
            if after_step is not None:
                after_step(solver)
            if args.method == "fe":
                stopped_by = mesh_failure(solver)
            if stopped_by:
                break
        if stopped_by:
            break
        if write_files:
            tag = f"{target:.2f}mm"
            output.plot_snapshot(f"{args.out}/snapshot_{tag}.png", solver, f"{name}, {args.method}")
            output.plot_quadrature_field(f"{args.out}/effective_strain_{tag}.png", solver, "effective_strain",
                                         "effective strain")
            output.plot_quadrature_field(f"{args.out}/effective_stress_{tag}.png", solver, "effective_stress",
                                         "effective stress")
            series.write(solver, solver.time)
    if progress is not None:
        progress.close()
    if series is not None:
        series.close()
    wall = time.perf_counter() - start
    strokes = np.array([r.stroke for r in solver.history])
    loads = np.array([r.load for r in solver.history])
    disc = solver.disc
    volume_final = solver.volume()
    summary = {
        "method": args.method, "friction": args.friction, "step": args.step,
        "steps": len(solver.history), "newton_iterations": solver.total_iterations, "wall_time_s": wall,
        "volume_initial": volume_initial, "volume_final": volume_final,
        "volume_change": volume_final / volume_initial - 1.0,
        "n_fe_cells": comm.allreduce(len(disc.fe_cells), op=MPI.SUM), "n_efg_nodes": disc.n_efg,
        "n_interface_cells": comm.allreduce(len(disc.interface_cells), op=MPI.SUM), "ranks": comm.size,
        "final_stroke_mm": solver.stroke(), "final_load": float(loads[-1]) if len(loads) else 0.0,
        "contact_nodes": dict(zip((d.name for d in solver.contact.dies), solver.contact.active_counts())),
        "conversions": solver.conversions, "refinements": solver.refinements, "stopped_by": stopped_by,
        "timings_s": solver.timings(),
    }
    summary.update(extra_summary or {})
    if args.out is not None:
        output.write_load_stroke(f"{args.out}/load_stroke.csv", strokes, loads, comm)
        output.write_summary(f"{args.out}/summary.json", summary, comm)
        output.plot_load_stroke(f"{args.out}/load_stroke.png", strokes, loads, f"{name}, {args.method}",
                                summary.get("load_unit", "N"), None, comm)
    return summary, strokes, loads


def make_discretization(args, fe_mesh):
    if args.method == "efg":
        return de.Discretization.element_free(fe_mesh, args.alpha_scale, args.quadrature_degree)[0]
    return fe_mesh


def solver_settings(args):
    """The scenes' :class:`dolfinx_efg.SolverSettings`: the defaults plus the command-line switches."""
    return de.SolverSettings(zone_end_release=args.zone_end_release)


def abort_on_error():
    """Under MPI, an uncaught exception on one rank aborts the job (the others would wait in a collective)."""
    if MPI.COMM_WORLD.size == 1:
        return
    previous = sys.excepthook

    def hook(kind, value, traceback):
        previous(kind, value, traceback)
        sys.stderr.flush()
        MPI.COMM_WORLD.Abort(1)

    sys.excepthook = hook


def new_parser(description):
    return argparse.ArgumentParser(description=description)


def parse_scene_args(parser, argv, max_fillet):
    """Parse, check the common arguments and ``--fillet`` in (0, max_fillet) mm."""
    args = parser.parse_args(argv)
    check_common_arguments(parser, args)
    if not (0.0 < args.fillet < max_fillet):
        parser.error(f"--fillet must be in (0, {max_fillet:g}) mm, got {args.fillet}")
    return args
