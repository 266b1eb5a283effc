"""Truth dynamics of the rover on a slope (paper Appendix, Eqs. 21-35)."""

from .friction import projected_gauss_seidel
from .stepper import ContactInfo, MoreauStepper, Physics
from .terrain import Patches, Terrain, TerrainSample
from .vehicle import Vehicle, kinetic_energy, normal_loads

__all__ = [
    "ContactInfo",
    "MoreauStepper",
    "Patches",
    "Physics",
    "Terrain",
    "TerrainSample",
    "Vehicle",
    "kinetic_energy",
    "normal_loads",
    "projected_gauss_seidel",
]
