"""The shipped vehicles as the tests use them, loaded from their files (runtime/core/vehicles/*.toml): the only place a
vehicle's values live."""

from __future__ import annotations

from runtime.core.vehicle import builtin
from tools.sim.params import HydroParams

MICRO = builtin("micro_auv")
MICRO_LIMITS = MICRO.actuators
MICRO_HYDRO = HydroParams.from_vehicle(MICRO)
REMUS = builtin("remus100")
