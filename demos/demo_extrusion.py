# ---
# jupytext:
#   text_representation:
#     extension: .py
#     format_name: light
# ---

# # Axisymmetric forward-backward extrusion (adaptive FE-EFG coupling)
#
# The paper's extrusion example: a billet of radius 20 mm and height 18 mm (399 nodes,
# 360 cells), $\bar\sigma = 209.0\,\bar\varepsilon^{0.122}$ MPa, in a container (wall at
# $r = 20$ mm). The paper gives no die drawings; the project's documented choice (all
# parameters): a ram moving down at 1 mm/s whose face is flat for $r \le 10$ mm, then a
# 2 mm fillet (centre $(10, h + 2)$) up into a vertical wall at $r = 12$ mm, so metal
# flows backward into the annulus $12 < r < 20$; a fixed bottom die, flat at $z = 0$
# for $r \ge 12$ mm with a 2 mm fillet (centre $(12, -2)$) down into a central orifice
# of radius 10 mm, so metal flows forward; friction $m = 0.3$ on all tools. The run
# goes to 2.84 mm ram displacement; the axial velocity $V_z(r)$ is sampled at
# $z = 2.0$ and $13.0$ mm at the end (`velocity_profiles.csv`, `velocity_profiles.png`).
#
#     python3 demos/demo_extrusion.py --method adaptive --out results/extrusion

# +
import csv
import os
import sys

import numpy as np
from mpi4py import MPI

import dolfinx_efg as de
import forming_scene as scene

SNAPSHOTS = (0.84, 1.30, 1.93, 2.84)
PROFILE_HEIGHTS = (2.0, 13.0)


def parse_args(argv=None):
    parser = scene.new_parser("Axisymmetric forward-backward extrusion (dolfinx_efg)")
    scene.add_common_arguments(parser, stroke=2.84, step=0.09)
    # Larger supports than the upsetting default: the first converted region at the ram
    # fillet is a single cell (12 EFG nodes); with alpha_scale 2 its first step diverged
    # under the old x1.5 interface supports. With the cover rule (efg.INTERFACE_COVER_MARGIN)
    # 2 runs too and gives the same curve (adaptive against fe 9.9 %, with 2.5 10.1 %).
    parser.set_defaults(alpha_scale=2.5)
    parser.add_argument("--fillet", type=float, default=2.0, help="ram and die fillet radius (mm)")
    parser.add_argument("--resolution", type=int, default=1, help="refinement of the 399-node billet")
    return scene.parse_scene_args(parser, argv, max_fillet=8.0)


def tools(height, fillet, friction):
    """Ram, bottom die with orifice and container, each traversed with the billet on its left."""
    r = fillet
    ram = de.RigidDie("ram", [de.Segment((10.0 + r, height + 50.0), (10.0 + r, height + r)),
                              de.Arc((10.0, height + r), r, 0.0, -90.0),
                              de.Segment((10.0, height), (-1.0, height))], velocity=(0.0, -1.0), friction=friction)
    die = de.RigidDie("die", [de.Segment((10.0, -50.0), (10.0, -r)), de.Arc((10.0 + r, -r), r, 180.0, 90.0),
                              de.Segment((10.0 + r, 0.0), (25.0, 0.0))], friction=friction)
    container = de.RigidDie("container", [de.Segment((20.0, -50.0), (20.0, height + 50.0))], friction=friction)
    return [ram, die, container]


def build_model(args, comm=MPI.COMM_WORLD):
    billet = de.axisymmetric_billet(args.resolution, comm=comm)
    material = de.PowerLaw(209.0, 0.122)
    planes = [de.SymmetryPlane("axis", (0.0, 0.0), (1.0, 0.0))]
    fe_mesh = de.FEMesh(billet.mesh)
    solver = de.RigidPlasticSolver(scene.make_discretization(args, fe_mesh), material,
                                   tools(billet.y0 + billet.height, args.fillet, args.friction), planes,
                                   axisymmetric=True, height=billet.height,
                                   settings=scene.solver_settings(args))
    return billet, solver


def velocity_profiles(solver, heights, n=41):
    """Vz(r) on lines z = const from the nodal velocities (linear interpolation of the nodes)."""
    from scipy.interpolate import griddata
    comm = solver.comm
    disc = solver.disc
    x = np.vstack(comm.allgather(disc.coordinates()[disc.owned]))
    v = np.vstack(comm.allgather(solver._u_nodes()[disc.owned]))
    rows = []
    for z in heights:
        r = np.linspace(0.0, x[:, 0].max(), n)
        vz = griddata(x, v[:, 1], np.stack([r, np.full(n, z)], axis=1), method="linear")
        rows += [(z, ri, vi) for ri, vi in zip(r, vz) if np.isfinite(vi)]
    return rows


def write_profiles(out, rows, comm):
    if comm.rank != 0:
        return
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "velocity_profiles.csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["z_mm", "r_mm", "vz_mm_s"])
        writer.writerows(rows)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    data = np.array(rows)
    for z in np.unique(data[:, 0]):
        sel = data[:, 0] == z
        ax.plot(data[sel, 1], data[sel, 2], "o-", ms=3, label=f"z = {z:.1f} mm")
    ax.set_xlabel("r (mm)")
    ax.set_ylabel("axial velocity Vz (mm/s)")
    ax.legend()
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "velocity_profiles.png"), dpi=120)
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    billet, solver = build_model(args)
    summary, strokes, loads = scene.run_scene("extrusion", args, solver, SNAPSHOTS,
                                              {"geometry": "axisymmetric", "load_unit": "N",
                                               "fillet_mm": args.fillet})
    rows = velocity_profiles(solver, PROFILE_HEIGHTS)
    if args.out is not None:
        write_profiles(args.out, rows, solver.comm)
    return summary, strokes, loads


if __name__ == "__main__":
    scene.abort_on_error()
    summary, _, _ = main()
    if MPI.COMM_WORLD.rank == 0:
        print({k: summary[k] for k in ("final_stroke_mm", "stopped_by", "steps", "newton_iterations",
                                       "wall_time_s", "volume_change")}, file=sys.stderr)
# -
