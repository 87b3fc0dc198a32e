"""Rigid-plastic flow solver: Newton-Raphson with line search, contact and step control.

One time step solves the nonlinear equations of eq. 18 for the velocity at a
fixed configuration, then moves the nodes (updated Lagrangian, paper section
"Governing equations"). Design choices, all parameters of :class:`SolverSettings`:

* **Penalty** ``alpha = penalty * sigma_ref / rate_ref`` (MPa s) with
  ``sigma_ref`` the flow stress at strain 0.1 and ``rate_ref = |V_die| / H0``;
  default ``penalty = 1e5`` (production codes use >= 1e3): the volume lost to
  compressibility, ~ sigma/(alpha rate) per unit strain, is then 1e-5.
* **Limiting strain rate** ``rate_0 = limiting_rate_ratio * rate_ref`` (default
  1 %): below it the flow stress is linear in the rate (rigid zones).
* **Newton** (eq. 18) on the energy-rate functional, with a backtracking
  (Armijo) line search on the functional itself, which is convex at a fixed
  state, so every damped step decreases it. Converged when the velocity
  correction, the residual and the contact constraint are all small.
  The first step starts from rest: the first iteration is then a linear-viscous
  (Stokes) solve, which is the initial velocity guess.
* **Step cut-back**: a Newton failure (no convergence, a non-finite value or a
  singular tangent) restores the step's start and halves the step, up to
  ``max_cutbacks`` times, then raises :class:`NewtonDivergedError`.
* **Time integration**: the explicit update ``x += v dt`` loses volume at
  first order in the step (homogeneous compression: 1 % volume at 50 %
  reduction with 1 % steps). The default ``"ab2"`` moves nodes and accumulates
  strain with the second-order Adams-Bashforth rule ``x += dt ((1 + w) v_n - w
  v_{n-1})``, ``w = dt / (2 dt_{n-1})``, one solve per step; the first steps
  is plain Euler. Measured on frictionless compression to 50 % with 1 % steps:
  volume change 4.6e-4 instead of 1e-2. ``"euler"`` is the plain update.
  (A predictor-corrector midpoint rule, also second order, was tried and
  dropped: twice the solves, and on the rate-independent square billet, whose
  functional is nearly flat along X-shaped shear mechanisms, it amplified
  mechanism perturbations step after step; so did ramping the first AB2 steps.)
* **Effective strain** accumulates at the 2 x 2 quadrature points with the same
  rule as the nodes; the flow stress of a solve is taken at the strain of the
  step's start.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx

from .contact import ContactManager
from .forms import RigidPlasticForms
from .system import CoupledSystem

__all__ = ["SolverSettings", "RigidPlasticSolver", "NewtonDivergedError", "StepRecord"]


class NewtonDivergedError(RuntimeError):
    """The Newton iterations of a step failed even after the allowed cut-backs."""


class _StepFailed(Exception):
    pass


@dataclass
class SolverSettings:
    """Numerical settings of the rigid-plastic solver (see the module doc)."""

    penalty: float = 1e5
    limiting_rate_ratio: float = 1e-2
    contact_penalty: float = 1e2
    friction_velocity_ratio: float = 1e-2
    velocity_tolerance: float = 1e-8
    residual_tolerance: float = 1e-6
    constraint_tolerance: float = 1e-9
    max_iterations: int = 60
    max_cutbacks: int = 6
    time_integration: str = "ab2"
    linear_solver: str = "auto"
    contact_tolerance: float = 1e-4

    def __post_init__(self):
        positive = ("penalty", "limiting_rate_ratio", "contact_penalty", "friction_velocity_ratio",
                    "velocity_tolerance", "residual_tolerance", "constraint_tolerance",
                    "contact_tolerance")
        for name in positive:
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"solver setting {name} must be a finite number > 0, got {value!r}")
        if self.max_iterations < 1 or self.max_cutbacks < 0:
            raise ValueError("max_iterations must be >= 1 and max_cutbacks >= 0")
        if self.time_integration not in ("ab2", "euler"):
            raise ValueError(f"time_integration must be 'ab2' or 'euler', got {self.time_integration!r}")
        if self.linear_solver not in ("auto", "petsc", "mumps"):
            raise ValueError(f"linear_solver must be 'auto', 'petsc' or 'mumps', got {self.linear_solver!r}")


@dataclass
class StepRecord:
    """What one converged step produced."""

    stroke: float          # die displacement where the load was evaluated (mm)
    load: float            # load of the reference die (N per mm depth, or N)
    forces: list           # force vector of each die on the billet
    iterations: int
    dt: float
    volume: float
    contact_nodes: list = field(default_factory=list)
    cutbacks: int = 0      # step halvings this step needed


class RigidPlasticSolver:
    """Rigid-plastic FE solver on a DOLFINx mesh (paper eq. 17-28).

    Args:
        fe_mesh: :class:`dolfinx_efg.fe_mesh.FEMesh` of the billet.
        material: :class:`dolfinx_efg.materials.Material`.
        dies: rigid dies; the first moving one is the reference for the load.
        planes: symmetry planes (:class:`dolfinx_efg.contact.SymmetryPlane`).
        axisymmetric: (r, z) axisymmetry instead of plane strain.
        height: nominal billet height (mm), for the reference strain rate.
        settings: :class:`SolverSettings`.
    """

    def __init__(self, fe_mesh, material, dies, planes=(), axisymmetric=False, height=None,
                 settings=None):
        self.settings = settings or SolverSettings()
        self.fe_mesh = fe_mesh
        self.material = material
        self.axisymmetric = axisymmetric
        self.comm = fe_mesh.comm
        moving = [d for d in dies if d.moving]
        if not moving:
            raise ValueError("at least one die must move (give it a non-zero velocity)")
        self.reference_die = moving[0]
        x = fe_mesh.coordinates()
        if height is None:
            height = self.comm.allreduce(np.ptp(x[:, 1]) if len(x) else 0.0, op=MPI.MAX)
        speed = max(np.linalg.norm(d.velocity) for d in dies)
        self.reference_rate = speed / height
        self.reference_stress = float(material.flow_stress(0.1, self.reference_rate))
        self.alpha = self.settings.penalty * self.reference_stress / self.reference_rate
        self.limiting_rate = self.settings.limiting_rate_ratio * self.reference_rate

        self.forms = RigidPlasticForms(fe_mesh.V, axisymmetric, material.rate_sensitivity)
        self.forms.penalty.value = self.alpha
        self.forms.limiting_rate.value = self.limiting_rate
        self.u = self.forms.u
        edges = fe_mesh.boundary_edges
        lengths = np.linalg.norm(x[edges[:, 1]] - x[edges[:, 0]], axis=1)
        total = self.comm.allreduce(np.array([lengths.sum(), lengths.size], float), op=MPI.SUM)
        self.cell_size = total[0] / max(total[1], 1.0)
        tolerance = self.settings.contact_tolerance * self.cell_size
        self.contact = ContactManager(fe_mesh, dies, planes, axisymmetric, tolerance)
        self.contact.set_penalty(self.alpha, x, self.cell_size, self.settings.contact_penalty)
        self.friction_velocity = self.settings.friction_velocity_ratio * speed

        n_cells = fe_mesh.n_cells_local
        self.qp_dofs = self.forms.qp_dofs(n_cells)
        self.cells_all = np.arange(n_cells, dtype=np.int32)
        self.effective_strain = np.zeros((n_cells, 4))
        self.effective_rate = np.full((n_cells, 4), self.reference_rate)
        self.volume_form = fe_mesh.volume_form(axisymmetric)

        self.system = CoupledSystem(fe_mesh.V)
        self.system.finalize(self.forms.jacobian[0])
        self.A = self.system.create_matrix()
        self.b = self.system.create_vector()
        self.du = self.system.create_vector()
        self._setup_linear_solver()
        self.time = 0.0
        self.history: list[StepRecord] = []
        self._previous = None
        self.total_iterations = 0
        self._check_dies_touch(dies, x)
        self.fe_mesh.set_coordinates(self.contact.capture(x))
        self.contact.refresh_active_ghosts()

    # -- set-up helpers --------------------------------------------------------
    def _setup_linear_solver(self):
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOperators(self.A)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("lu")
        choice = self.settings.linear_solver
        if choice == "mumps" or (choice == "auto" and self.comm.size > 1):
            pc.setFactorSolverType("mumps")
        else:
            pc.setFactorSolverType("petsc")
        self.ksp = ksp

    def _check_dies_touch(self, dies, x):
        """Refuse fixed dies that do not touch the billet at the start (it would float)."""
        boundary = x[self.fe_mesh.boundary_nodes]
        for die in dies:
            gap_now = die.signed_distance(boundary).min() if len(boundary) else np.inf
            gap_now = self.comm.allreduce(gap_now, op=MPI.MIN)
            if die.moving:
                continue
            if gap_now > self.contact.tolerance:
                raise ValueError(f"fixed die {die.name!r} does not touch the billet (gap {gap_now:.4g} mm): "
                                 "the billet would be unsupported; move the die onto the billet")

    def check_die_reaches(self, die, stroke):
        """Raise if moving ``die`` does not reach the billet within ``stroke`` (mm)."""
        x = self.fe_mesh.coordinates()[self.fe_mesh.boundary_nodes]
        direction = die.velocity / np.linalg.norm(die.velocity)
        final = die.displacement + direction * stroke
        gap = die.signed_distance(x, final).min() if len(x) else np.inf
        gap = self.comm.allreduce(gap, op=MPI.MIN)
        if gap > self.contact.tolerance:
            raise ValueError(f"die {die.name!r} never touches the billet: after a stroke of {stroke:.4g} mm "
                             f"it is still {gap:.4g} mm away")

    # -- state -------------------------------------------------------------------
    def _u_nodes(self):
        return self.u.x.array.reshape(-1, 2)

    def _set_hardening(self, strain):
        self.forms.hardening.x.array[self.qp_dofs.ravel()] = self.material.hardening(strain).ravel()

    def _nodal_flow_stress(self, strain, rate):
        """Cell-averaged flow stress lumped to nodes (MPa), consistent in parallel."""
        sigma_cell = self.material.flow_stress(strain, rate).mean(axis=1)
        cells = self.fe_mesh.cells[: self.fe_mesh.n_cells_owned]
        sums = np.zeros((self.fe_mesh.n_local, 2))
        np.add.at(sums[:, 0], cells.ravel(), np.repeat(sigma_cell[: len(cells)], 4))
        np.add.at(sums[:, 1], cells.ravel(), 1.0)
        sums = self.fe_mesh.sum_to_owners(sums)
        return sums[:, 0] / np.maximum(sums[:, 1], 1.0)

    def _energy(self):
        local = sum(dolfinx.fem.assemble_scalar(f) for f in self.forms.energy)
        total = self.comm.allreduce(local, op=MPI.SUM)
        contact_energy, _, _ = self.contact.contributions(self._u_nodes(), need_matrix=False)
        return total + self.comm.allreduce(contact_energy, op=MPI.SUM)

    def _assemble_residual(self):
        """Internal force (DOLFINx forms) plus contact/friction into ``self.b``.

        Returns the internal force at owned nodes (the reactions) and the
        contact tangent blocks at the same velocity, for the Newton matrix.
        """
        self.system.assemble_vector(self.b, self.forms.residual)
        internal = self.b.getArray(readonly=True)[: 2 * self.fe_mesh.n_owned].reshape(-1, 2).copy()
        self.internal_norm = self.b.norm()
        _, residuals, tangents = self.contact.contributions(self._u_nodes())
        self.system.add_vector_entries(self.b, residuals)
        self.b.assemble()
        return internal, tangents

    def _reactions(self, internal):
        reactions = np.zeros((self.fe_mesh.n_local, 2))
        reactions[: self.fe_mesh.n_owned] = internal
        return reactions

    def residual_and_tangent(self):
        """Total residual and Newton tangent at the current velocity ``self.u``.

        For checks (finite differences, symmetry); uses the current contact
        state, hardening and friction state. Returns (residual copy, matrix).
        """
        self.contact.prepare(self.fe_mesh.coordinates())
        _, tangents = self._assemble_residual()
        residual = self.b.copy()
        self.system.assemble_matrix(self.A, self.forms.jacobian, tangents)
        return residual, self.A

    def prepare_step_state(self):
        """Hardening and friction state of the step's start (as :meth:`advance` sets them)."""
        self._set_hardening(self.effective_strain)
        self.contact.set_friction_state(self._nodal_flow_stress(self.effective_strain, self.effective_rate),
                                        self.friction_velocity)

    # -- Newton ------------------------------------------------------------------
    def newton(self):
        """Solve eq. 18 at the current configuration; returns (iterations, reactions)."""
        s = self.settings
        speed = np.linalg.norm(self.reference_die.velocity)
        self.contact.prepare(self.fe_mesh.coordinates())
        correction = np.inf
        for iteration in range(1, s.max_iterations + 1):
            internal, tangents = self._assemble_residual()
            residual_norm = self.b.norm()
            if not np.isfinite(residual_norm):
                raise _StepFailed("non-finite residual")
            violation = self.contact.constraint_violation(self._u_nodes())
            converged = (correction <= s.velocity_tolerance * speed
                         and residual_norm <= s.residual_tolerance * max(self.internal_norm, 1e-300)
                         and violation <= s.constraint_tolerance * speed)
            if converged:
                if self.contact.release_tensile(self._reactions(internal)):
                    self.contact.prepare(self.fe_mesh.coordinates())
                    correction = np.inf
                    continue
                return iteration - 1, self._reactions(internal)
            self.system.assemble_matrix(self.A, self.forms.jacobian, tangents)
            self.b.scale(-1.0)
            self.ksp.setOperators(self.A)
            self.ksp.solve(self.b, self.du)
            reason = self.ksp.getConvergedReason()
            if reason < 0:
                raise _StepFailed(f"linear solve failed (PETSc reason {reason}): singular tangent; "
                                  "is the billet held by dies or symmetry planes?")
            step = self._line_search()
            correction = step * self.du.norm(PETSc.NormType.NORM_INFINITY)
            if not np.isfinite(correction):
                raise _StepFailed("non-finite velocity correction")
            self.contact.update_multipliers(self._u_nodes())
        raise _StepFailed(f"no convergence in {s.max_iterations} iterations "
                          f"(residual {residual_norm:.3e}, correction {correction:.3e} mm/s)")

    def _line_search(self):
        """Backtracking on the energy-rate functional; applies s * du to u, returns s."""
        du_fe, _ = self.system.owned_views(self.du)
        n = du_fe.size
        u_owned = self.u.x.array[:n].copy()
        slope = -self.b.dot(self.du)  # b holds -r, so r . du = -(b . du)
        energy0 = self._energy()
        step = 1.0
        for _ in range(8):
            self.u.x.array[:n] = u_owned + step * du_fe
            self.u.x.scatter_forward()
            energy = self._energy()
            if np.isfinite(energy) and energy <= energy0 + 1e-4 * step * slope + 1e-14 * abs(energy0):
                return step
            step *= 0.5
        return step * 2.0

    # -- stepping ----------------------------------------------------------------
    def _solve_at(self, x, strain, displacement_dies):
        for die, d in zip(self.contact.dies, displacement_dies):
            die.displacement = d
        self.fe_mesh.set_coordinates(x)
        self.contact.update_normals(x)
        self._set_hardening(strain)
        return self.newton()

    def advance(self, dt):
        """One step of length ``dt`` (s) with cut-back; returns the :class:`StepRecord`."""
        dies = self.contact.dies
        x0 = self.fe_mesh.coordinates()
        d0 = [die.displacement.copy() for die in dies]
        u0 = self.u.x.array.copy()
        contact0 = self.contact.state()
        strain0 = self.effective_strain
        cutbacks = 0
        while True:
            try:
                record = self._advance_once(dt, x0, d0, strain0)
                break
            except _StepFailed as failure:
                cutbacks += 1
                self.fe_mesh.set_coordinates(x0)
                for die, d in zip(dies, d0):
                    die.displacement = d.copy()
                self.u.x.array[:] = u0
                self.contact.restore(contact0)
                if cutbacks > self.settings.max_cutbacks:
                    raise NewtonDivergedError(
                        f"Newton did not converge at stroke {self.stroke():.4f} mm after {cutbacks - 1} "
                        f"step cut-backs (last step {dt:.3g} s): {failure}. Try a smaller step, a lower "
                        "penalty or a larger limiting_rate_ratio.") from None
                dt *= 0.5
        record.cutbacks = cutbacks
        self.history.append(record)
        return record

    def _advance_once(self, dt, x0, d0, strain0):
        dies = self.contact.dies
        self.prepare_step_state()
        iterations, reactions = self._solve_at(x0, strain0, d0)
        rate0 = self._rate()
        rate = rate0
        load_stroke = self._stroke_of(d0)
        v = self._u_nodes().copy()
        previous, self._previous = self._previous, (v.copy(), rate0.copy(), dt)
        if self.settings.time_integration == "ab2" and previous is not None:
            # Adams-Bashforth 2 on the nodal trajectories and the strain, variable step.
            v_prev, rate_prev, dt_prev = previous
            w = 0.5 * dt / dt_prev
            v = (1.0 + w) * v - w * v_prev
            rate = (1.0 + w) * rate0 - w * rate_prev
        forces = self.contact.die_forces(reactions)
        x1 = x0 + dt * v
        for die, d in zip(dies, d0):
            die.displacement = d + dt * die.velocity
        self.fe_mesh.set_coordinates(x1)
        self.effective_strain = strain0 + dt * rate
        self.effective_rate = rate0
        self.time += dt
        # Nodes reaching a die become contact nodes (fold-over), put on the die surface.
        x1 = self.contact.capture(x1)
        self.contact.refresh_active_ghosts()
        self.fe_mesh.set_coordinates(x1)
        self.total_iterations += iterations
        k = self.contact.dies.index(self.reference_die)
        direction = self.reference_die.velocity / np.linalg.norm(self.reference_die.velocity)
        return StepRecord(stroke=load_stroke, load=float(forces[k] @ direction), forces=forces,
                          iterations=iterations, dt=dt, volume=self.volume(),
                          contact_nodes=self.contact.active_counts())

    def _rate(self):
        rate = self.forms.rate_expression.eval(self.cells_all)
        return rate.reshape(len(self.cells_all), 4)

    def _stroke_of(self, displacements):
        k = self.contact.dies.index(self.reference_die)
        return float(np.linalg.norm(displacements[k]))

    def stroke(self) -> float:
        """Current displacement of the reference die (mm)."""
        return float(np.linalg.norm(self.reference_die.displacement))

    def volume(self) -> float:
        """Billet volume: mm^2 (per mm depth) in plane strain, mm^3 in axisymmetry."""
        return self.fe_mesh.assemble_scalar(self.volume_form)

    def run(self, stroke: float, step: float, callback=None):
        """Advance the reference die by ``stroke`` mm in steps of ``step`` mm.

        Args:
            stroke: total die displacement (mm), > 0.
            step: die displacement per step (mm), > 0.
            callback: called with each :class:`StepRecord`.
        Returns:
            The list of step records.
        """
        if not np.isfinite(stroke) or stroke <= 0.0:
            raise ValueError(f"stroke must be > 0 mm, got {stroke!r}")
        if not np.isfinite(step) or step <= 0.0:
            raise ValueError(f"step must be > 0 mm, got {step!r}")
        self.check_die_reaches(self.reference_die, stroke)
        speed = np.linalg.norm(self.reference_die.velocity)
        target = self.stroke() + stroke
        start = time.perf_counter()
        while self.stroke() < target - 1e-12 * target:
            record = self.advance(min(step, target - self.stroke()) / speed)
            if callback is not None:
                callback(record)
        self.wall_time = time.perf_counter() - start
        return self.history
