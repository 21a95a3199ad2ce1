"""Vehicle: two bogies of two adjacent wagons, Hertz contact, wheel and rail irregularities."""

from tz3d.vehicle.bogies import VehicleModel, build_vehicle
from tz3d.vehicle.contact import hertz_force, hertz_stiffness
from tz3d.vehicle.irregularity import Irregularity, build_irregularity

__all__ = ["VehicleModel", "build_vehicle", "hertz_force", "hertz_stiffness", "Irregularity",
           "build_irregularity"]
