"""Truth dynamics of the rover on a slope (paper Appendix, Eqs. 21-35)."""

from .friction import friction_force, solve_box_qp
from .stepper import ContactInfo, MoreauStepper, Physics
from .terrain import Patches, Terrain, TerrainSample
from .vehicle import Vehicle, contact_jacobian, kinetic_energy, normal_loads

__all__ = [
    "ContactInfo",
    "MoreauStepper",
    "Patches",
    "Physics",
    "Terrain",
    "TerrainSample",
    "Vehicle",
    "contact_jacobian",
    "friction_force",
    "kinetic_energy",
    "normal_loads",
    "solve_box_qp",
]
