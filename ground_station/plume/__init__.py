"""PDE plume simulator (pure core plus the small :class:`Plume` shell).

Solves ``∂ρ/∂t = k∇²ρ − w·∇ρ + f_d + f_c`` (paper eq. 2.1, with an optional uniform wind)
on a rectangle with zero-flux walls. See ``docs/architecture.md`` for the contract.
"""

from .grid import Grid, PlumeInputError
from .ledger import Ledger
from .model import Plume, StepReport, SubstepResult, substep
from .sensors import Sampler, SensorMesh, grid_positions, sample
from .sinks import FOOTPRINT_KINDS, Footprints, apply_sinks, footprint_boxes, footprint_weights
from .solver import METHODS, DctSolver, SparseSolver, fv_operator, laplacian_eigenvalues, make_solver
from .sources import ConstantSource, ExpSource, PulseSource, Source, deposit, source_increment, total_mass_between

__all__ = [
    "Grid",
    "PlumeInputError",
    "Ledger",
    "Plume",
    "StepReport",
    "SubstepResult",
    "substep",
    "Sampler",
    "SensorMesh",
    "grid_positions",
    "sample",
    "FOOTPRINT_KINDS",
    "apply_sinks",
    "footprint_weights",
    "footprint_boxes",
    "Footprints",
    "METHODS",
    "DctSolver",
    "SparseSolver",
    "fv_operator",
    "laplacian_eigenvalues",
    "make_solver",
    "ConstantSource",
    "ExpSource",
    "PulseSource",
    "Source",
    "deposit",
    "source_increment",
    "total_mass_between",
]
