"""vehicle-plant: the simulated VTOL (eqs 1-5), its disturbance Delta, IMU and deck contact."""

from services.vehicle_plant.contact import ContactEvent
from services.vehicle_plant.disturbance import Disturbance, DisturbanceParams
from services.vehicle_plant.dynamics import AppliedCommand, Plant, PlantParams, PlantState
from services.vehicle_plant.imu import Imu, ImuParams, ImuSample

__all__ = [
    "AppliedCommand",
    "ContactEvent",
    "Disturbance",
    "DisturbanceParams",
    "Imu",
    "ImuParams",
    "ImuSample",
    "Plant",
    "PlantParams",
    "PlantState",
]
