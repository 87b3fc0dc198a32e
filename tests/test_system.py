"""The combined [DOLFINx FE | extra] PETSc system: layout, couplings, assembly, solve."""
import numpy as np
import pytest
import ufl
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
from dolfinx_efg import CoupledSystem

SPRING = 3.0        # stiffness of the extra-to-FE couplings
EXTRA_DIAGONAL = 2.0
ANCHORS = np.array([[0.5, 0.5], [0.25, 0.75]])  # FE nodes the two extra nodes couple to


def field(x):
    return np.stack([np.sin(x[:, 0]) + x[:, 1], np.cos(2 * x[:, 1]) - x[:, 0]], axis=1)


def extra_values():
    return np.array([[1.5, -0.5], [0.25, 2.0]])


def gather_dense(A, comm):
    """The whole matrix as a dense array on every rank (small test matrices only)."""
    r0, r1 = A.getOwnershipRange()
    n = A.getSize()[0]
    rows = A.getValues(np.arange(r0, r1, dtype=PETSc.IntType), np.arange(n, dtype=PETSc.IntType))
    return np.vstack(comm.allgather(rows))


def build(comm, declare=True):
    mesh = dolfinx.mesh.create_unit_square(comm, 8, 8, dolfinx.mesh.CellType.quadrilateral)
    V = dolfinx.fem.VectorFunctionSpace(mesh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    a = dolfinx.fem.form(ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx + ufl.inner(u, v) * ufl.dx)
    system = CoupledSystem(V)
    x = V.tabulate_dof_coordinates()[:, :2]
    n_owned = V.dofmap.index_map.size_local
    # Extra nodes 0 and 1 are owned by rank 0; a rank owning an anchor FE node ghosts its partner.
    anchor_nodes = [np.flatnonzero(np.linalg.norm(x[:n_owned] - p, axis=1) < 1e-12) for p in ANCHORS]
    mine = [k for k, nodes in enumerate(anchor_nodes) if nodes.size]
    if comm.rank == 0:
        system.set_extra_nodes(2)
        extra_local = {0: 0, 1: 1}
    else:
        system.set_extra_nodes(0, ghosts=mine, ghost_owners=[0] * len(mine))
        extra_local = {k: i for i, k in enumerate(mine)}
    couplings = np.array([[anchor_nodes[k][0], system.n_fe_local + extra_local[k]] for k in mine],
                         dtype=np.int32).reshape(-1, 2)
    if declare:
        system.add_couplings(couplings)
    system.finalize(a)
    return mesh, V, a, system, couplings, x


def spring_matrices(n):
    k = SPRING * np.kron(np.array([[1.0, -1.0], [-1.0, 1.0]]), np.eye(2))
    # block order (FE node, extra node), component fastest: reorder kron(2x2, I2)
    return np.repeat(k[None], n, axis=0)


def test_layout_assembly_and_dense_solve():
    comm = MPI.COMM_WORLD
    mesh, V, a, system, couplings, x = build(comm)
    A = system.create_matrix()
    extra_diag_blocks = (system.n_fe_local + np.arange(system.n_extra_owned, dtype=np.int32))[:, None]
    extra = [(couplings, spring_matrices(len(couplings))),
             (extra_diag_blocks, np.repeat(EXTRA_DIAGONAL * np.eye(2)[None], system.n_extra_owned, axis=0))]
    system.assemble_matrix(A, [a], extra)
    assert A.getInfo()["mallocs"] == 0
    assert A.getSize() == (2 * (81 + 2), 2 * (81 + 2))

    # Apply to a known vector: FE part from a field of the coordinates, extra part known.
    xv = system.create_vector()
    n_fe = 2 * system.n_fe_owned
    arr = xv.getArray()
    arr[:n_fe] = field(x[: system.n_fe_owned]).ravel()
    if comm.rank == 0:
        arr[n_fe:] = extra_values().ravel()
    xv.setArray(arr)
    y = system.create_vector()
    A.mult(xv, y)

    # Reference: DOLFINx's own matrix in DOLFINx numbering plus the springs by hand.
    A_ref = dolfinx.fem.petsc.assemble_matrix(a)
    A_ref.assemble()
    f = dolfinx.fem.Function(V)
    f.x.array[:] = field(x).ravel()
    y_ref = A_ref.createVecLeft()
    A_ref.mult(f.vector, y_ref)
    expected = y_ref.getArray().reshape(-1, 2).copy()
    for k_anchor, p in enumerate(ANCHORS):
        hit = np.flatnonzero(np.linalg.norm(x[: system.n_fe_owned] - p, axis=1) < 1e-12)
        if hit.size:
            expected[hit[0]] += SPRING * (field(p[None])[0] - extra_values()[k_anchor])
    y_fe, y_extra = system.owned_views(y)
    assert np.allclose(y_fe.reshape(-1, 2), expected, rtol=1e-13, atol=1e-12)
    if comm.rank == 0:
        expected_extra = SPRING * (extra_values() - field(ANCHORS)) + EXTRA_DIAGONAL * extra_values()
        assert np.allclose(y_extra.reshape(-1, 2), expected_extra, rtol=1e-13, atol=1e-12)

    # Solve with MUMPS (parallel-safe) and compare with a dense solve of the gathered matrix.
    b = system.create_vector()
    b.set(1.0)
    solution = system.create_vector()
    ksp = PETSc.KSP().create(comm)
    ksp.setOperators(A)
    ksp.setType("preonly")
    ksp.getPC().setType("lu")
    ksp.getPC().setFactorSolverType("mumps")
    ksp.solve(b, solution)
    dense = gather_dense(A, comm)
    reference = np.linalg.solve(dense, np.ones(dense.shape[0]))
    got = np.concatenate(comm.allgather(solution.getArray()))
    assert np.max(np.abs(got - reference)) <= 1e-12 * np.max(np.abs(reference))


def test_fe_block_equals_dolfinx_matrix():
    comm = MPI.COMM_WORLD
    mesh, V, a, system, couplings, x = build(comm)
    A = system.create_matrix()
    system.assemble_matrix(A, [a])
    dense = gather_dense(A, comm)
    A_ref = dolfinx.fem.petsc.assemble_matrix(a)
    A_ref.assemble()
    dense_ref = gather_dense(A_ref, comm)
    # global combined dof of every DOLFINx global dof
    imap = V.dofmap.index_map
    local = np.arange(2 * system.n_fe_local)
    dolfinx_global = (2 * imap.local_to_global(np.arange(system.n_fe_local, dtype=np.int32))[:, None]
                      + np.arange(2)).ravel()
    combined_global = system.lgmap.getIndices()[local]
    pairs = np.concatenate(comm.allgather(np.stack([dolfinx_global, combined_global], axis=1)))
    permutation = np.empty(dense_ref.shape[0], dtype=np.int64)
    permutation[pairs[:, 0]] = pairs[:, 1]
    fe_block = dense[np.ix_(permutation, permutation)]
    assert np.max(np.abs(fe_block - dense_ref)) <= 1e-14 * np.max(np.abs(dense_ref))
    # the extra rows and columns hold nothing but what was added (nothing here)
    extra = np.setdiff1d(np.arange(dense.shape[0]), permutation)
    assert extra.size == 4 and np.all(dense[extra] == 0.0)


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="a one-rank PETSc error would hang the others")
def test_undeclared_coupling_is_an_allocation_error():
    mesh, V, a, system, couplings, x = build(MPI.COMM_SELF, declare=False)
    A = system.create_matrix()
    with pytest.raises(PETSc.Error) as error:
        system.add_matrix_entries(A, couplings, spring_matrices(len(couplings)))
        A.assemble()
    assert error.value.ierr == 63


def test_summed_insertion_equals_one_set_values_per_element():
    # Many overlapping element matrices on FE blocks (as EFG cells overlap): the second
    # assembly with the same block array goes through the pre-summed CSR path; both
    # assemblies give the same matrix as adding every element by hand.
    comm = MPI.COMM_WORLD
    mesh, V, a, system, couplings, x = build(comm)
    rng = np.random.default_rng(5 + comm.rank)
    # Element block lists: a cell's vertices and those of three other cells: k = 16 with repeats.
    n_cells = mesh.topology.index_map(2).size_local
    dofmap = V.dofmap.list.array.reshape(-1, 4)[:n_cells]
    blocks = np.concatenate([np.roll(dofmap, s, axis=0) for s in range(4)], axis=1).astype(np.int32)
    system = CoupledSystem(V)
    system.add_couplings(blocks)
    system.finalize(a)
    assert blocks.shape[0] * blocks.shape[1] ** 2 >= 4096    # large enough for the summed path
    values = rng.uniform(-1.0, 1.0, (len(blocks), 32, 32))
    A = system.create_matrix()
    results = []
    for _ in range(2):
        system.assemble_matrix(A, [], [(blocks, values)])
        results.append(gather_dense(A, comm))
    assert system._summed_insertion(blocks) is not None     # the second pass used the cached plan
    # Reference: dense sum of all element matrices in combined global numbering.
    dofs = system.lgmap.getIndices()[CoupledSystem.block_dofs(blocks)]
    n = A.getSize()[0]
    local = np.zeros((n, n))
    np.add.at(local, (dofs[:, :, None], dofs[:, None, :]), values)
    expected = comm.allreduce(local, op=MPI.SUM)
    for dense in results:
        assert np.max(np.abs(dense - expected)) <= 1e-13 * np.max(np.abs(expected))
    assert np.count_nonzero(expected) > 0


def test_fe_mesh_of_a_submesh_knows_ghost_vertices_no_local_cell_uses():
    """After cells are removed (a conversion), a rank may hold ghost vertices none of its cells use.

    ``create_submesh`` keeps ghosts of the removed cells' vertices; no local cell
    links their dofs to geometry nodes. Their coordinates must still equal the
    owner's (they move with the owner's velocity), and moving the nodes must move
    them and leave every other geometry node alone.
    """
    from dolfinx_efg import FEMesh
    comm = MPI.COMM_WORLD
    mesh = dolfinx.mesh.create_rectangle(comm, [[0.0, 0.0], [4.0, 3.0]], [8, 6], dolfinx.mesh.CellType.quadrilateral)
    parent = FEMesh(mesh)
    centres = parent.coordinates()[parent.cells[: parent.n_cells_owned]].mean(axis=1)
    keep = np.flatnonzero(np.linalg.norm(centres - [2.0, 1.5], axis=1) > 0.8).astype(np.int32)
    fe = FEMesh(dolfinx.mesh.create_submesh(mesh, 2, keep)[0])
    if comm.size > 1:       # the case this test is about occurs on 2 ranks (2 such vertices each)
        assert comm.allreduce(int(np.count_nonzero(fe.isolated)), op=MPI.SUM) > 0
    x = fe.coordinates()
    assert np.all(x >= -1e-12) and np.all(x <= [4.0 + 1e-12, 3.0 + 1e-12])
    assert np.array_equal(fe.owner_values(x), x)           # ghosts hold their owner's coordinates
    moved = 1.5 * x + 0.25
    fe.set_coordinates(moved)
    assert np.array_equal(fe.coordinates(), moved)
    assert np.array_equal(fe.owner_values(fe.coordinates()), moved)
