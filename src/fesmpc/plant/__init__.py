"""The simulated leg (plant): what a rig would be, in software. See :mod:`fesmpc.plant.leg`."""

from .leg import (
    PERTURBED,
    PERTURBED_STATIC,
    Disturbance,
    PlantConfig,
    Reading,
    SimulatedLeg,
    make_plant,
    virtual_params,
)

__all__ = [
    "PlantConfig",
    "Reading",
    "SimulatedLeg",
    "virtual_params",
    "make_plant",
    "Disturbance",
    "PERTURBED",
    "PERTURBED_STATIC",
]
