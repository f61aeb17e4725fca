"""State and action layouts, defined once.

Full 6-DOF state x (12,) in SI units, NED world frame and body frame as in `runtime.core.vehicle`:
    x = [η, ν],  η = [x_n, y_e, z_d, φ, θ, ψ] (m, m, m, rad, rad, rad),  ν = [u, v, w, p, q, r] (m/s, rad/s).
Action a (3,): [thrust (N), elevator (rad), rudder (rad)], signs as in `runtime.core.actuators`.

The paper writes η1 = [ξ, η, ζ] (Table 1 lists "ζ η ζ", a typo); here they are x_n, y_e, z_d.
"""

from __future__ import annotations

ETA = slice(0, 6)
POS = slice(0, 3)
ATT = slice(3, 6)
NU = slice(6, 12)
NU1 = slice(6, 9)
NU2 = slice(9, 12)
N_STATE = 12

ETA_NAMES = ("x_n", "y_e", "z_d", "phi", "theta", "psi")
NU_NAMES = ("u", "v", "w", "p", "q", "r")
NU_UNITS = ("m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s")
NU_DOT_UNITS = ("m/s^2", "m/s^2", "m/s^2", "rad/s^2", "rad/s^2", "rad/s^2")
ETA_UNITS = ("m", "m", "m", "rad", "rad", "rad")
TAU_NAMES = ("X", "Y", "Z", "K", "M", "N")
TAU_UNITS = ("N", "N", "N", "N m", "N m", "N m")
ACTION_NAMES = ("thrust", "elevator", "rudder")
ACTION_UNITS = ("N", "rad", "rad")
N_ACTION = 3

# Rollout state of the `attitude` model variant (§4.2, no DVL): x = [φ, θ, ψ, p, q, r] (rad, rad/s).
ATT_STATE_ATT = slice(0, 3)
ATT_STATE_RATES = slice(3, 6)
N_ATT_STATE = 6
