"""Vector fields of the simulated micro-AUV: eq (25) in Fossen's form, propeller eq (26)-(27), fin lift.

    M ν̇ + C(ν) ν + D(ν) ν + g(η) = τ                                                    (25)
    M = M_RB + M_A (both diagonal: origin at the centre of mass, principal axes, diagonal added mass)
    C(ν) ν = C_RB(ν) ν + C_A(ν) ν, D(ν) ν = (D_lin + D_quad |ν|) ν, g(η) from W = B and BG.

The free surface (optional, `submerged_fraction`): the part of the hull above z = 0 loses its buoyancy and its
fins their lift, so a vehicle that climbs to the surface becomes heavy there and cannot fly out of the water.

All functions are pure and batched over a leading axis; inputs are never modified.

References:
    [paper] eq (8)-(9), (25)-(27), Table 2.
    [Fossen] Handbook of Marine Craft Hydrodynamics and Motion Control, 2011: eq (3.44) C_RB, (6.43) C_A
        for diagonal M_A, (4.6) g(η).
    [Prestero] Verification of a six-DOF simulation model for the REMUS AUV, 2001, §3.6 fin lift.
"""

from __future__ import annotations

import numpy as np

from runtime.core.kinematics import eta_rate
from runtime.core.restoring import restoring_rows
from tools.sim.params import HydroParams

# Plant state s (B, 15): η (6), ν (6), applied elevator δe and rudder δr (rad), propeller speed n (rev/s).
S_ETA = slice(0, 6)
S_NU = slice(6, 12)
S_FINS = slice(12, 14)
S_PROP = 14
N_PLANT = 15


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        -1,
    )


def rigid_body_mass(hp: HydroParams) -> np.ndarray:
    """(6,) diagonal of M_RB: (m, m, m, I_xx, I_yy, I_zz)."""
    v = hp.vehicle
    return np.array([v.mass_kg] * 3 + list(v.inertia_kg_m2))


def coriolis_rigid_body(nu: np.ndarray, hp: HydroParams) -> np.ndarray:
    """C_RB(ν) ν, (B, 6): [m ν2 × ν1, ν2 × I ν2] (origin at the centre of mass)."""
    mrb = rigid_body_mass(hp)
    nu1, nu2 = nu[..., 0:3], nu[..., 3:6]
    return np.concatenate([mrb[0] * _cross(nu2, nu1), _cross(nu2, mrb[3:6] * nu2)], -1)


def coriolis_added_mass(nu: np.ndarray, hp: HydroParams) -> np.ndarray:
    """C_A(ν) ν, (B, 6), for diagonal M_A: [ν2 × a, ν1 × a + ν2 × b], a = M_A11 ν1, b = M_A22 ν2.

    The yaw and pitch rows carry the Munk moment (Y_v̇ − X_u̇) u v, which destabilises; the fins stabilise.
    """
    ma = np.asarray(hp.added_mass)
    nu1, nu2 = nu[..., 0:3], nu[..., 3:6]
    a, b = ma[0:3] * nu1, ma[3:6] * nu2
    return np.concatenate([_cross(nu2, a), _cross(nu1, a) + _cross(nu2, b)], -1)


def damping(nu: np.ndarray, hp: HydroParams) -> np.ndarray:
    """D(ν) ν, (B, 6): linear plus quadratic damping of Table 2 (always dissipative)."""
    return (np.asarray(hp.linear_damping) + np.asarray(hp.quadratic_damping) * np.abs(nu)) * nu


def submerged_fraction(depth_m: np.ndarray, hp: HydroParams) -> np.ndarray:
    """(B,) share of the hull under water for the (B,) depth z of its centre (NED, z down, the surface at z = 0).

    The hull is taken as a level cylinder of diameter D, and the share as its immersed circular segment's part of
    the cross-section:
        f = ½ + (d √(1 − d²) + arcsin d) / π,   d = clip(2 z / D, −1, 1),
    0 above z = −D/2, exactly 1 below z = D/2 (there the dynamics are eq (25) to the bit), C¹ in between.
    Left out on purpose, as second order for keeping the vehicle in the water: the waterline's tilt with pitch and
    roll (a hull of length L pitched by θ spans L sin θ + D cos θ, so a pitched hull breaks the surface at one end
    first), the shift of the centre of buoyancy, wave-making drag, the change of added mass near the surface, and
    the propeller ventilating.
    """
    d = np.clip(2.0 * np.asarray(depth_m, dtype=float) / hp.vehicle.diameter_m, -1.0, 1.0)
    f = 0.5 + (d * np.sqrt(1.0 - d * d) + np.arcsin(d)) / np.pi
    return np.where(d >= 1.0, 1.0, f)


def restoring(eta: np.ndarray, hp: HydroParams, submerged: np.ndarray | float = 1.0) -> np.ndarray:
    """g(η), (B, 6), Fossen (4.6) with the origin at the CG (`runtime.core.restoring`), buoyancy f B (f:
    `submerged_fraction`).

    With W = B and the CB straight above the CG (the built-in vehicle) only the righting moments remain; a
    positively buoyant vehicle (B > W) rises; at the surface the lost buoyancy pulls the vehicle down and the
    righting moment shrinks with it.
    """
    phi, theta = eta[..., 3], eta[..., 4]
    rows = restoring_rows(np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta), hp.vehicle, submerged)
    return np.stack(rows, -1)


def propeller(n_prop: np.ndarray, hp: HydroParams) -> tuple[np.ndarray, np.ndarray]:
    """Eq (26)-(27): (B,) propeller speed rev/s -> thrust T (N) and shaft torque Q (N m), each (B,)."""
    nn = n_prop * np.abs(n_prop)
    return hp.thrust_coefficient * nn, hp.torque_coefficient * nn


def propeller_speed_for_thrust(thrust_n: np.ndarray, hp: HydroParams) -> np.ndarray:
    """Inverse of eq (26): (B,) thrust N -> (B,) propeller speed rev/s."""
    return np.sign(thrust_n) * np.sqrt(np.abs(thrust_n) / hp.thrust_coefficient)


def steady_surge(thrust_n: np.ndarray, hp: HydroParams) -> np.ndarray:
    """(B,) steady u (m/s) where the (B,) thrust (N) balances Table 2's surge damping: T = d1 u + d2 u²."""
    d1, d2 = hp.linear_damping[0], hp.quadratic_damping[0]
    return (-d1 + np.sqrt(d1 * d1 + 4 * d2 * np.maximum(thrust_n, 0.0))) / (2 * d2)


def control_forces(nu: np.ndarray, fins: np.ndarray, n_prop: np.ndarray, hp: HydroParams,
                   submerged: np.ndarray | float = 1.0) -> np.ndarray:  # fmt: skip
    """τ of eq (25), (B, 6): propeller thrust and torque reaction, elevator and rudder lift.

    Fin lift (Prestero §3.6, linear lift): each fin pair at x_f sees the effective angle of attack of its
    deflection and of the local cross-flow (v + x_f r for the rudder, w − x_f q for the elevator), which
    also makes the fins the vehicle's weathercock stability:
        Y_r = −k (u|u| δr + |u| (v + x_f r)),   N = x_f Y_r    (δr > 0: nose to starboard)
        Z_e =  k (u|u| δe − |u| (w − x_f q)),   M = −x_f Z_e   (δe > 0: nose up)
    At the surface the lift is scaled by the hull's submerged share f (1 under water): the fins are taken to
    break the surface with the hull, whatever their span.
    """
    k, xf = hp.fin_lift_kg_m, hp.fin_x_m
    u, v, w, q, r = nu[..., 0], nu[..., 1], nu[..., 2], nu[..., 4], nu[..., 5]
    delta_e, delta_r = fins[..., 0], fins[..., 1]
    y_rudder = -k * (u * np.abs(u) * delta_r + np.abs(u) * (v + xf * r)) * submerged
    z_elevator = k * (u * np.abs(u) * delta_e - np.abs(u) * (w - xf * q)) * submerged
    thrust, torque = propeller(n_prop, hp)
    # The hull takes the reaction of the shaft torque of a right-handed propeller: −Q about x.
    return np.stack([thrust, y_rudder, z_elevator, -torque, -xf * z_elevator, xf * y_rudder], -1)


def nu_dot(eta: np.ndarray, nu: np.ndarray, tau: np.ndarray, hp: HydroParams,
           submerged: np.ndarray | float = 1.0) -> np.ndarray:  # fmt: skip
    """Eq (25) solved for ν̇, (B, 6); M is diagonal, so the solve is a division. submerged: f of g(η)."""
    mass = rigid_body_mass(hp) + np.asarray(hp.added_mass)
    rhs = (tau - coriolis_rigid_body(nu, hp) - coriolis_added_mass(nu, hp) - damping(nu, hp)
           - restoring(eta, hp, submerged))  # fmt: skip
    return rhs / mass


def external_tau(eta: np.ndarray, nu: np.ndarray, nudot: np.ndarray, tau: np.ndarray, hp: HydroParams,
                 submerged: np.ndarray | float = 1.0) -> np.ndarray:  # fmt: skip
    """The external force and moment (X, Y, Z, K, M, N) of eq (8)-(9), (B, 6): everything acting on the rigid body.

    τ_ext = τ − M_A ν̇ − C_A(ν) ν − D(ν) ν − g(η); by eq (25) it equals M_RB ν̇ + C_RB(ν) ν.
    """
    return (tau - np.asarray(hp.added_mass) * nudot - coriolis_added_mass(nu, hp) - damping(nu, hp)
            - restoring(eta, hp, submerged))  # fmt: skip


def rigid_body_tau(nu: np.ndarray, nudot: np.ndarray, hp: HydroParams) -> np.ndarray:
    """Left-hand sides of eq (8)-(9), (B, 6): M_RB ν̇ + C_RB(ν) ν."""
    return rigid_body_mass(hp) * nudot + coriolis_rigid_body(nu, hp)


def plant_rate(s: np.ndarray, cmd: np.ndarray, hp: HydroParams, free_surface: bool = False) -> np.ndarray:
    """ṡ of the full plant, (B, 15), for the (B, 15) plant state and (B, 3) actuator command.

    cmd = (thrust in the vehicle's unit, N or rpm; elevator rad, rudder rad), already inside the actuator ranges.
    The fins follow the command through the servo model (first-order lag saturated at the servo speed), the
    propeller speed follows the commanded speed (or the speed of the commanded thrust) with a first-order lag.
    free_surface: model the surface at z = 0 (`submerged_fraction`); without it the water is everywhere.
    """
    eta, nu, fins, n_prop = s[..., S_ETA], s[..., S_NU], s[..., S_FINS], s[..., S_PROP]
    submerged = submerged_fraction(eta[..., 2], hp) if free_surface else 1.0
    tau = control_forces(nu, fins, n_prop, hp, submerged)
    rate = np.asarray(hp.servo_rate_rad_s)
    fins_dot = np.clip((cmd[..., 1:3] - fins) / np.asarray(hp.servo_time_constant_s), -rate, rate)
    n_dot = (hp.propeller_speed_command(cmd[..., 0]) - n_prop) / hp.prop_time_constant_s
    nudot = nu_dot(eta, nu, tau, hp, submerged)
    return np.concatenate([eta_rate(eta, nu), nudot, fins_dot, n_dot[..., None]], -1)
