"""PDE plume simulator (pure core plus the small :class:`Plume` shell).

Solves ``∂ρ/∂t = k∇²ρ − w·∇ρ + f_d + f_c`` (paper eq. 2.1, with an optional uniform wind)
on a rectangle with zero-flux walls. See ``docs/architecture.md`` for the contract.
"""

import importlib

from .grid import Grid, PlumeInputError
from .ledger import Ledger
from .sensors import Sampler, SensorMesh, sample
from .sinks import FOOTPRINT_KINDS, CellSinkOperator, Footprints, SinkOperator, apply_sinks, cell_footprints, footprint_boxes, footprint_weights
from .sources import ConstantSource, ExpSource, PulseSource, Source, deposit, source_increment, total_mass_between

# The solver and the model import scipy (~1 s); they load on first use, so a process that
# needs only the grid and the sensor layout (an onboard agent) starts without them.
_LAZY = {name: ".model" for name in ("Plume", "StepReport", "SubstepResult", "substep")}
_LAZY.update({name: ".solver" for name in ("METHODS", "DctSolver", "SparseSolver", "fv_operator",
                                            "laplacian_eigenvalues", "make_solver")})


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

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
    "sample",
    "FOOTPRINT_KINDS",
    "apply_sinks",
    "footprint_weights",
    "footprint_boxes",
    "cell_footprints",
    "Footprints",
    "SinkOperator",
    "CellSinkOperator",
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
