"""Custom integration kernels of the rigid-plastic functional (paper eq. 17-28).

The DOLFINx forms (:mod:`dolfinx_efg.forms`) integrate the retained FE cells.
Everything else (EFG background cells, interface elements) is integrated here
from *shape data*: at every quadrature point ``q`` of an integration cell ``c``
the shape functions ``Psi_a`` (paper eq. 5) and their gradients over the cell's
padded list of ``k`` dof blocks (combined local indices of
:class:`dolfinx_efg.system.CoupledSystem`). For an EFG cell ``Psi = phi``
(MLS, eq. 7), for an interface cell ``Psi = N-bar`` (eq. 4); the kernel does not
care which.

The functional is the same as the UFL one, term for term:

* plastic power ``int h (rate^2 + rate_0^2)^((m+1)/2) / (m+1) w dA`` with
  ``rate^2 = 2/3 e.e``, ``e = B u`` and ``B`` the strain-rate matrix of eq. 25
  (plane strain, rows ``[e_xx, e_yy, sqrt2 e_xy]``) or eq. 27 (axisymmetric,
  rows ``[e_rr, e_zz, e_tt = u_r / r, sqrt2 e_rz]``), ``w = 1`` or ``2 pi r``;
* volumetric penalty ``alpha/2 (C^T e)^2 w`` at one point per cell (the
  reduced integration of the ``alpha/(2V) (int e_V dV)^2`` term of eq. 17, as
  the FE part uses), so EFG does not lock.

Residual and tangent are its exact first and second derivatives (Newton
matrix of eq. 18-22, with the regularised rate). Element vectors are ordered
component-fastest (``2 a + i``), as :meth:`CoupledSystem.block_dofs`.

Everything is batched over cells with ``np.einsum``/``np.matmul``: no Python
loop over cells or points.
"""
from __future__ import annotations

from dataclasses import dataclass

import basix
import numpy as np

__all__ = ["quadrature_rule", "bilinear_shape", "map_to_cells", "ShapeData", "pad_shape_rows",
           "RigidPlasticKernel", "SQRT2"]

SQRT2 = np.sqrt(2.0)
# basix numbers quadrilateral vertices in tensor-product order; this is the
# counter-clockwise order used by the package's cell arrays.
_TENSOR_TO_CCW = np.array([0, 1, 3, 2])


def quadrature_rule(degree: int):
    """Gauss-Jacobi rule on the reference square [0, 1]^2 from basix.

    Args:
        degree: polynomial degree integrated exactly (2-3: 2 x 2 points,
            4-5: 3 x 3, 6-7: 4 x 4, ...).

    Returns:
        (points (nq, 2), weights (nq,)); the weights sum to 1.
    """
    if int(degree) != degree or degree < 0:
        raise ValueError(f"quadrature degree must be a non-negative integer, got {degree!r}")
    points, weights = basix.make_quadrature(basix.CellType.quadrilateral, int(degree))
    return np.asarray(points), np.asarray(weights)


def bilinear_shape(points: np.ndarray):
    """Bilinear quadrilateral shape functions at reference points.

    Args:
        points: (nq, 2) reference coordinates in [0, 1]^2.

    Returns:
        (N (nq, 4), dN (nq, 4, 2)): values and reference gradients, vertices
        counter-clockwise from (0, 0).
    """
    element = basix.create_element(basix.ElementFamily.P, basix.CellType.quadrilateral, 1)
    tab = element.tabulate(1, np.asarray(points, dtype=float))   # (3, nq, 4, 1)
    values = tab[0, :, _TENSOR_TO_CCW, 0].T
    grads = np.stack([tab[1, :, _TENSOR_TO_CCW, 0].T, tab[2, :, _TENSOR_TO_CCW, 0].T], axis=2)
    return np.ascontiguousarray(values), np.ascontiguousarray(grads)


def map_to_cells(cell_coordinates: np.ndarray, N: np.ndarray, dN: np.ndarray):
    """Physical points, Jacobian determinants and FE gradients of bilinear cells.

    Args:
        cell_coordinates: (nc, 4, 2) vertex coordinates, counter-clockwise (mm).
        N, dN: from :func:`bilinear_shape`.

    Returns:
        (x (nc, nq, 2) mm, det_J (nc, nq) mm^2, grad_N (nc, nq, 4, 2) 1/mm).
    """
    x = np.einsum("qa,cai->cqi", N, cell_coordinates)
    jac = np.einsum("qaj,cai->cqij", dN, cell_coordinates)        # d x_i / d xi_j
    det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]
    inv = np.empty_like(jac)
    inv[..., 0, 0], inv[..., 1, 1] = jac[..., 1, 1] / det, jac[..., 0, 0] / det
    inv[..., 0, 1], inv[..., 1, 0] = -jac[..., 0, 1] / det, -jac[..., 1, 0] / det
    grad = np.einsum("qaj,cqji->cqai", dN, inv)
    return x, det, grad


@dataclass
class ShapeData:
    """Shape functions of integration cells on padded block lists.

    Attributes:
        blocks: (nc, k) combined local block indices (padding repeats a valid
            block with zero shape values).
        phi: (nc, nq, k) shape values at the plastic-term points.
        grad: (nc, nq, k, 2) shape gradients (1/mm).
        weight: (nc, nq) quadrature weight x det J x (2 pi r in axisymmetry).
        radius: (nc, nq) r of the points (mm; axisymmetric hoop term).
        phi0, grad0, weight0, radius0: the same at the one reduced point
            (cell centre) of the volumetric penalty, shapes (nc, k), (nc, k, 2),
            (nc,), (nc,).
    """

    blocks: np.ndarray
    phi: np.ndarray
    grad: np.ndarray
    weight: np.ndarray
    radius: np.ndarray
    phi0: np.ndarray
    grad0: np.ndarray
    weight0: np.ndarray
    radius0: np.ndarray

    @property
    def n_cells(self) -> int:
        return self.blocks.shape[0]


def pad_shape_rows(phi, dphi_dx, dphi_dy, n_cells: int, points_per_cell: int):
    """Per-cell union of the nonzero columns of CSR shape rows, padded.

    Args:
        phi, dphi_dx, dphi_dy: ``scipy.sparse.csr_matrix`` (n_cells *
            points_per_cell, n_blocks) of shape values/gradients, rows ordered
            cell-major; the derivative matrices must have (a subset of) the
            sparsity of ``phi`` (as :func:`dolfinx_efg.mls.shape_functions`).
        n_cells: number of cells.
        points_per_cell: rows per cell.

    Returns:
        (blocks (n_cells, k) int32, values (n_cells, ppc, k), grads (n_cells, ppc, k, 2)).
    """
    n_rows = n_cells * points_per_cell
    if phi.shape[0] != n_rows:
        raise ValueError(f"expected {n_rows} shape rows, got {phi.shape[0]}")
    n_blocks = phi.shape[1]
    coo = phi.tocoo()
    rows, cols = coo.row, coo.col
    cell = rows // points_per_cell
    # Union per cell: unique (cell, column) keys, sorted.
    keys = cell.astype(np.int64) * n_blocks + cols
    union = np.unique(keys)
    union_cell = union // n_blocks
    counts = np.bincount(union_cell, minlength=n_cells)
    if np.any(counts == 0):
        raise ValueError(f"integration cell {int(np.flatnonzero(counts == 0)[0])} has no shape functions")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = int(counts.max())
    slot_of_union = np.arange(union.size) - starts[union_cell]
    blocks = np.repeat((union[starts] % n_blocks)[:, None], k, axis=1).astype(np.int32)
    blocks[union_cell, slot_of_union] = (union % n_blocks).astype(np.int32)
    slot = slot_of_union[np.searchsorted(union, keys)]
    q = rows % points_per_cell
    values = np.zeros((n_cells, points_per_cell, k))
    grads = np.zeros((n_cells, points_per_cell, k, 2))
    values[cell, q, slot] = coo.data
    for i, derivative in enumerate((dphi_dx, dphi_dy)):
        d = derivative.tocoo()
        d_cell = d.row // points_per_cell
        d_slot = slot_of_union[np.searchsorted(union, d_cell.astype(np.int64) * n_blocks + d.col)]
        grads[d_cell, d.row % points_per_cell, d_slot, i] = d.data
    return blocks, values, grads


class RigidPlasticKernel:
    """Energy, residual and tangent of eq. 17 on :class:`ShapeData` cells.

    Args:
        axisymmetric: (r, z) axisymmetry (eq. 27-28) instead of plane strain
            (eq. 25-26).
        rate_sensitivity: m in ``sigma = h(eps) rate^m``.
    """

    def __init__(self, axisymmetric: bool, rate_sensitivity: float = 0.0):
        self.axisymmetric = bool(axisymmetric)
        self.m = float(rate_sensitivity)
        self.n_strain = 4 if axisymmetric else 3
        # C of eq. 26/28 in the row order of strain_matrix.
        self.C = np.array([1.0, 1.0, 1.0, 0.0]) if axisymmetric else np.array([1.0, 1.0, 0.0])

    def strain_matrix(self, phi, grad, radius):
        """B of eq. 25/27: (..., n_strain, 2k) from phi (..., k), grad (..., k, 2)."""
        shape = phi.shape
        k = shape[-1]
        B = np.zeros(shape[:-1] + (self.n_strain, k, 2))
        gx, gy = grad[..., 0], grad[..., 1]
        B[..., 0, :, 0] = gx
        B[..., 1, :, 1] = gy
        shear = 3 if self.axisymmetric else 2
        B[..., shear, :, 0] = gy / SQRT2
        B[..., shear, :, 1] = gx / SQRT2
        if self.axisymmetric:
            B[..., 2, :, 0] = phi / radius[..., None]
        return B.reshape(shape[:-1] + (self.n_strain, 2 * k))

    def evaluate(self, data: ShapeData, u_blocks: np.ndarray, hardening: np.ndarray,
                 limiting_rate: float, penalty: float, need_vector=True, need_matrix=True, secant=False):
        """Integrate the functional over the cells of ``data``.

        Args:
            data: :class:`ShapeData`.
            u_blocks: (n_local_blocks, 2) velocities of all combined local blocks (mm/s).
            hardening: (nc, nq) h(eps) at the points (MPa s^m).
            limiting_rate: rate_0 (1/s).
            penalty: alpha (MPa s).
            need_vector, need_matrix: what to compute.
            secant: the direct (Picard) tangent instead of Newton's: the term of
                d2 psi / d rate2^2 (the rate direction) is left out.

        Returns:
            (energy on these cells (N mm/s per mm, or N mm/s), residual (nc, 2k)
            or None, tangent (nc, 2k, 2k) or None, effective rate (nc, nq) 1/s).
        """
        m = self.m
        if data.n_cells == 0:                  # a rank without cells of this kind
            k2 = 2 * data.blocks.shape[1]
            return (0.0, np.zeros((0, k2)) if need_vector or need_matrix else None,
                    np.zeros((0, k2, k2)) if need_matrix else None, np.zeros(data.weight.shape))
        ue = u_blocks[data.blocks].reshape(data.n_cells, -1)                 # (nc, 2k)
        B = self.strain_matrix(data.phi, data.grad, data.radius)             # (nc, nq, ns, 2k)
        e = np.einsum("cqsd,cd->cqs", B, ue)
        rate2 = (2.0 / 3.0) * np.einsum("cqs,cqs->cq", e, e)
        s = rate2 + limiting_rate ** 2
        psi = hardening * s ** ((m + 1.0) / 2.0) / (m + 1.0)
        B0 = self.strain_matrix(data.phi0, data.grad0, data.radius0)         # (nc, ns, 2k)
        q0 = np.einsum("s,csd->cd", self.C, B0)                              # C^T B at the centre
        div = np.einsum("cd,cd->c", q0, ue)
        energy = float(np.sum(psi * data.weight) + 0.5 * penalty * np.sum(div ** 2 * data.weight0))
        residual = tangent = None
        if need_vector or need_matrix:
            # d psi / d rate2 and d2 psi / d rate2^2.
            d1 = 0.5 * hardening * s ** ((m - 1.0) / 2.0)
            Bte = np.einsum("cqsd,cqs->cqd", B, e)                           # B^T e
            coef1 = (4.0 / 3.0) * d1 * data.weight
            residual = np.einsum("cq,cqd->cd", coef1, Bte) + (penalty * div * data.weight0)[:, None] * q0
        if need_matrix:
            d2 = 0.25 * (m - 1.0) * hardening * s ** ((m - 3.0) / 2.0)
            coef2 = (16.0 / 9.0) * d2 * data.weight
            nc, nq, ns, nd = B.shape
            scaled = (B * coef1[:, :, None, None]).reshape(nc, nq * ns, nd)
            tangent = np.matmul(B.reshape(nc, nq * ns, nd).transpose(0, 2, 1), scaled)
            if not secant:
                tangent += np.matmul((Bte * coef2[:, :, None]).transpose(0, 2, 1), Bte)
            tangent += (penalty * data.weight0)[:, None, None] * q0[:, :, None] * q0[:, None, :]
        return energy, residual, tangent, np.sqrt(rate2)


def edge_rule():
    """Two Gauss points on each counter-clockwise edge of the reference square.

    Returns:
        (points (8, 2), edge index (8,) of each point, weights (8,) in edge
        parameter t in [0, 1]).
    """
    t = 0.5 + np.array([-0.5, 0.5]) / np.sqrt(3.0)
    corners = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    points = np.array([corners[e] + ti * (corners[(e + 1) % 4] - corners[e]) for e in range(4) for ti in t])
    return points, np.repeat(np.arange(4), 2), np.full(8, 0.5)


def consistent_shape_data(blocks, phi, grad, x, det, weights, vertex_coordinates, axisymmetric):
    """Variationally consistent integration of shape data (Chen, Hillman & Rueter 2013).

    MLS gradients integrated by Gauss rules on background cells violate the
    integration constraint ``int_c grad Psi_I dA = oint_dc Psi_I n ds``
    (divergence theorem), so a linear field fails the patch test and constant
    stress leaves spurious forces on interior nodes. This adds to the
    gradients of each cell the constant that restores the constraint, with
    the boundary integral taken by two Gauss points per edge:
    ``grad Psi_I += (b_I - a_I) / V_c``. Linear fields are untouched
    (their correction is zero), so the approximation keeps linear
    reproduction, and the discrete equations pass the linear patch test
    exactly, for any ``quadrature_degree``. In axisymmetry the constraint is
    the r-weighted one, ``int (r grad Psi + Psi e_r) dA = oint r Psi n ds``.

    The penalty point is made the exact cell mean of the volumetric rate,
    ``int e_V dV / V`` by the same boundary integral, so the penalty term is
    eq. 17's ``alpha / (2 V) (int e_V dV)^2`` per cell.

    Args:
        blocks: (nc, k) padded blocks.
        phi, grad: (nc, nq + 9, k), (nc, nq + 9, k, 2) at the plastic points,
            the centre and the 8 edge points of :func:`edge_rule` (in that order).
        x, det: (nc, nq + 9, 2), (nc, nq + 9) physical points and det J.
        weights: (nq,) plastic-point reference weights.
        vertex_coordinates: (nc, 4, 2) counter-clockwise vertices (mm).
        axisymmetric: r-weighted constraint and 2 pi r weights.

    Returns:
        :class:`ShapeData`.
    """
    nq = len(weights)
    _, edge_of_point, edge_weights = edge_rule()
    area_w = det[:, :nq] * weights                                   # mm^2
    r = x[:, :nq, 0] if axisymmetric else np.ones_like(area_w)
    d = np.roll(vertex_coordinates, -1, axis=1) - vertex_coordinates  # edge vectors
    normal_length = np.stack([d[..., 1], -d[..., 0]], axis=2)       # outward n * length
    phi_edge = phi[:, nq + 1:]
    r_edge = x[:, nq + 1:, 0] if axisymmetric else np.ones(phi_edge.shape[:2])
    b = np.einsum("cg,cgk,cgi->cki", edge_weights * r_edge, phi_edge, normal_length[:, edge_of_point])
    a = np.einsum("cq,cqki->cki", area_w * r, grad[:, :nq])
    mass = np.einsum("cq,cqk->ck", area_w, phi[:, :nq])               # int Psi dA
    if axisymmetric:
        a[..., 0] += mass
    volume = (area_w * r).sum(axis=1)                                # int r dA (or area)
    delta = (b - a) / volume[:, None, None]
    grad_plastic = grad[:, :nq] + delta[:, None]
    if axisymmetric:
        grad0 = b.copy()
        grad0[..., 0] -= mass
        grad0 /= volume[:, None, None]
        radius0 = x[:, nq, 0]
        phi0 = radius0[:, None] * mass / volume[:, None]
        weight = area_w * 2.0 * np.pi * r
        weight0 = 2.0 * np.pi * volume
    else:
        grad0 = b / volume[:, None, None]
        phi0 = phi[:, nq]
        radius0 = x[:, nq, 0]
        weight = area_w
        weight0 = volume
    return ShapeData(blocks=blocks, phi=phi[:, :nq], grad=grad_plastic, weight=weight, radius=x[:, :nq, 0],
                     phi0=phi0, grad0=grad0, weight0=weight0, radius0=radius0)
