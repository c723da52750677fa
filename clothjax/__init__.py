"""clothjax: a jit-compiled, differentiable Baraff–Witkin cloth simulator.

Implements Baraff & Witkin (1998) with the corrections of Pritchard (2003) §3.1:
√a-scaled (scale-invariant) stretch/shear conditions, the corrected damping Ċ, and
Ascher & Boxerman's MPCG. Self-collision is not handled.
"""

from .adaptive import AdaptiveResult, simulate_adaptive
from .colliders import Collider, Plane, RoundTable, Sphere
from .cpu import use_cpu_cores
from .forces import FORCE_TERMS, element_terms, energies, vertex_masses
from .integrators import INTEGRATORS, ORDER
from .mesh import Mesh, grid_mesh, load_obj_mesh, mesh_from_arrays, refine_1to4
from .model import ClothModel, Control, State, initial_state, make_control, make_model, no_control
from .params import TABLE_3_1, ClothParams
from .results import NEWTON_FAILED, NONFINITE, SOLVE_FAILED, SUCCESS, SimulationError
from .simulate import Rollout, simulate
from .static import StaticResult, equilibrium_jacobian, solve_static, static_energy, static_forces  # noqa: F401
from .step import SolverConfig, StepStats, step

__all__ = [
    "AdaptiveResult", "simulate_adaptive",
    "Collider", "Plane", "RoundTable", "Sphere", "use_cpu_cores", "FORCE_TERMS", "element_terms", "energies",
    "vertex_masses", "INTEGRATORS", "ORDER", "Mesh", "grid_mesh", "load_obj_mesh",
    "mesh_from_arrays", "refine_1to4", "ClothModel", "Control", "State", "initial_state",
    "make_control", "make_model", "no_control", "TABLE_3_1", "ClothParams", "NEWTON_FAILED", "NONFINITE",
    "SOLVE_FAILED", "SUCCESS", "SimulationError", "Rollout", "simulate", "SolverConfig", "StepStats", "step",
]
