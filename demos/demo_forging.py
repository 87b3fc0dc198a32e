# ---
# jupytext:
#   text_representation:
#     extension: .py
#     format_name: light
# ---

# # Plane-strain forging with a filleted punch (adaptive FE-EFG coupling)
#
# The paper's forging example (Liu, Dong & Li 2009): a $40 \times 40$ mm billet
# (441 nodes, 400 cells), $\bar\sigma = 68.9\,\bar\varepsilon^{0.1}$ MPa, on a fixed
# flat bottom die, pressed by a punch moving down at 1 mm/s to 13.72 mm. The paper
# gives no die drawing; the project's documented choice: the punch face is flat for
# $10 \le x \le 30$ mm with 5 mm fillets at both edges (arc centres at $(10, 45)$ and
# $(30, 45)$) turning up into vertical walls at $x = 5$ and $x = 35$; friction
# $m = 0.3$ on both tools. Material flows around the fillets, where elements distort
# and are converted to EFG by the monitor (angles $< 30°$ or $> 150°$, aspect ratio
# $> 3.5$, die interference $> 5\,\%$ of the original edge length).
#
#     python3 demos/demo_forging.py --method adaptive --out results/forging
#
# Outputs in `--out`: `load_stroke.csv`, `summary.json` (with the conversion events),
# `snapshot_*.png`, `effective_strain_*.png`, `effective_stress_*.png` at 2.96, 8.21,
# 11.97 and 13.72 mm, and a ParaView time series.

# +
import sys

from mpi4py import MPI

import dolfinx_efg as de
import forming_scene as scene

SNAPSHOTS = (2.96, 8.21, 11.97, 13.72)


def parse_args(argv=None):
    parser = scene.new_parser("Plane-strain forging with a filleted punch (dolfinx_efg)")
    scene.add_common_arguments(parser, stroke=13.72, step=0.4)
    parser.add_argument("--fillet", type=float, default=5.0, help="punch fillet radius (mm)")
    parser.add_argument("--resolution", type=int, default=1, help="refinement of the 441-node billet")
    return scene.parse_scene_args(parser, argv, max_fillet=10.0)


def punch(height, fillet, friction):
    """Punch face on 10 <= x <= 30 mm, fillets of radius ``fillet``, walls at x = 10 - r, 30 + r."""
    r = fillet
    top = height + 50.0
    profile = [de.Segment((30.0 + r, top), (30.0 + r, height + r)), de.Arc((30.0, height + r), r, 0.0, -90.0),
               de.Segment((30.0, height), (10.0, height)), de.Arc((10.0, height + r), r, -90.0, -180.0),
               de.Segment((10.0 - r, height + r), (10.0 - r, top))]
    return de.RigidDie("punch", profile, velocity=(0.0, -1.0), friction=friction)


def build_model(args, comm=MPI.COMM_WORLD):
    billet = de.plane_strain_billet(20 * args.resolution, comm=comm)
    material = de.PowerLaw(68.9, 0.1)
    dies = [punch(billet.y0 + billet.height, args.fillet, args.friction),
            de.flat_die("bottom", billet.y0, "up", friction=args.friction)]
    planes = [de.SymmetryPlane("centre line", (20.0, 0.0), (1.0, 0.0))]
    fe_mesh = de.FEMesh(billet.mesh)
    solver = de.RigidPlasticSolver(scene.make_discretization(args, fe_mesh), material, dies, planes,
                                   height=billet.height,
                                   settings=scene.solver_settings(args))
    return billet, solver


def main(argv=None):
    args = parse_args(argv)
    billet, solver = build_model(args)
    return scene.run_scene("forging", args, solver, SNAPSHOTS,
                           {"geometry": "plane-strain", "load_unit": "N/mm", "fillet_mm": args.fillet})


if __name__ == "__main__":
    scene.abort_on_error()
    summary, _, _ = main()
    if MPI.COMM_WORLD.rank == 0:
        print({k: summary[k] for k in ("final_stroke_mm", "stopped_by", "steps", "newton_iterations",
                                       "wall_time_s", "volume_change")}, file=sys.stderr)
# -
