"""dolfinx_efg: adaptive FE / element-free Galerkin coupling for bulk metal forming on DOLFINx.

Implements Liu, Dong & Li (2009), J. Zhejiang Univ. Sci. A 10(3):353-360: a
rigid-plastic flow formulation (eq. 17-28) on DOLFINx, MLS/EFG shape functions
(eq. 6-16) and Belytschko's ramp coupling (eq. 1-5). Units: mm, s, MPa, N.
"""
from .billets import Billet, axisymmetric_billet, plane_strain_billet, rectangular_billet
from .contact import SymmetryPlane
from .dies import Arc, RigidDie, Segment, flat_die
from .discretization import Discretization
from .efg import DEFAULT_ALPHA_SCALE, DEFAULT_EFG_QUADRATURE_DEGREE, EFGRegion
from .regions import cells_in_boxes
from .fe_mesh import FEMesh
from .materials import Material, PowerLaw, TabulatedCurve
from .solver import NewtonDivergedError, RigidPlasticSolver, SolverSettings, StepRecord
from .system import CoupledSystem

__version__ = "0.1.0"

__all__ = ["Billet", "axisymmetric_billet", "plane_strain_billet", "rectangular_billet",
           "SymmetryPlane", "Arc", "RigidDie", "Segment", "flat_die", "FEMesh", "Material",
           "PowerLaw", "TabulatedCurve", "NewtonDivergedError", "RigidPlasticSolver",
           "SolverSettings", "StepRecord", "CoupledSystem", "Discretization", "EFGRegion",
           "DEFAULT_ALPHA_SCALE", "DEFAULT_EFG_QUADRATURE_DEGREE", "cells_in_boxes"]
