"""The structured (fossen) model: passive by construction, for random states and random weights, not only trained."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from export.checkpoint import load_checkpoint, save_checkpoint
from export.fossen import LIFT_CAP, export_form, lift_factor
from export.model import ConfigError, Pinn, PinnConfig
from export.training import fit_scaling, trajectories
from runtime.core.kinematics import attitude_rate, eta_rate
from runtime.core.restoring import potential, restoring_rows
from runtime.core.vehicle import builtin
from tests.vehicles import MICRO
from tools.datagen import GeneratorConfig, generate
from tools.sim.dynamics import restoring
from tools.sim.params import HydroParams

VARIANTS = ("6dof", "attitude")


@pytest.fixture(scope="module")
def sim_ds():
    return generate(GeneratorConfig(n_trajectories=3, duration_s=60.0, n_train=2, seed=5), MICRO)


def random_model(variant: str, ds, seed: int, substeps: int = 2, gain: float = 1.0) -> Pinn:
    """A fossen model with the data's scaling and random weights (the network's last layer scaled by `gain`)."""
    torch.manual_seed(seed)
    c = PinnConfig(variant=variant, model="fossen", substeps=substeps, dt_s=ds.dt_s)
    m = Pinn(c, *fit_scaling(c, trajectories(ds, "train", variant), ds.vehicle), vehicle=ds.vehicle)
    with torch.no_grad():
        for net in (m.field.trunk, m.field.gain_net) + ((m.field.thrust_net,) if m.field.thrust_net is not None
                                                        else ()):  # fmt: skip
            for p in net.parameters():
                p.normal_(0.0, 0.5)
            net[-1].weight.mul_(gain)
        for name in ("added_mass_raw", "linear_damping_raw", "quadratic_damping_raw"):
            getattr(m.field, name).normal_(0.0, 2.0)
    return m.eval()


def random_states(variant: str, ds, n: int, seed: int, spread: float = 3.0) -> torch.Tensor:
    """States up to `spread` times the training envelope's velocities, any heading, roll and pitch within ±60°."""
    g = torch.Generator().manual_seed(seed)
    tr = trajectories(ds, "train", variant)
    n_state = tr.x.shape[-1]
    nu_std = torch.as_tensor(tr.x.reshape(-1, n_state).std(0), dtype=torch.float32)
    x = torch.randn(n, n_state, generator=g) * nu_std * spread
    att = slice(3, 6) if variant == "6dof" else slice(0, 3)
    x[:, att] = (torch.rand(n, 3, generator=g) * 2 - 1) * torch.tensor([1.05, 1.05, 3.14])
    return x


def test_restoring_rows_are_the_simulators(sim_ds):
    """One g(η): the simulator's plant and the model's known part are the same function, bit for bit."""
    hp = HydroParams.from_vehicle(builtin("remus100"))
    eta = np.random.default_rng(0).uniform(-1.2, 1.2, (50, 6))
    rows = restoring_rows(np.sin(eta[:, 3]), np.cos(eta[:, 3]), np.sin(eta[:, 4]), np.cos(eta[:, 4]), hp.vehicle)
    assert np.array_equal(np.stack(rows, -1), restoring(eta, hp))
    # torch gives the same numbers (float64)
    t = torch.as_tensor(eta)
    rows_t = restoring_rows(torch.sin(t[:, 3]), torch.cos(t[:, 3]), torch.sin(t[:, 4]), torch.cos(t[:, 4]), hp.vehicle)
    assert np.allclose(torch.stack(rows_t, -1).numpy(), restoring(eta, hp), atol=1e-12)


@pytest.mark.parametrize("vehicle", ["micro_auv", "remus100"])
def test_restoring_is_the_gradient_of_the_potential(vehicle):
    """g(η) = J(η)ᵀ ∂V/∂η: the power of the restoring forces along any motion is −dV/dt (what passivity needs)."""
    body = builtin(vehicle).body
    g = torch.Generator().manual_seed(1)
    eta = (torch.rand(64, 6, generator=g, dtype=torch.float64) * 2 - 1) * 1.2
    nu = torch.randn(64, 6, generator=g, dtype=torch.float64)
    eta.requires_grad_(True)
    v = potential(eta, body)
    (grad,) = torch.autograd.grad(v.sum(), eta)
    dv_dt = (grad * eta_rate(eta, nu)).sum(-1)
    s, c = torch.sin(eta[:, 3:5]), torch.cos(eta[:, 3:5])
    g_eta = torch.stack(restoring_rows(s[:, 0], c[:, 0], s[:, 1], c[:, 1], body), -1)
    assert torch.allclose(dv_dt, (g_eta * nu).sum(-1), atol=1e-9)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_energy_cannot_grow_without_input(variant, seed, sim_ds):
    """dE/dt = νᵀτ − νᵀDν <= 0 with zero command, at random states, for random weights (continuous time)."""
    m = random_model(variant, sim_ds, seed, gain=5.0)
    x = random_states(variant, sim_ds, 512, seed).requires_grad_(True)
    zero = torch.zeros(512, 3)
    e = m.field.energy(x)
    (grad,) = torch.autograd.grad(e.sum(), x)
    de_dt = (grad * m.rate(x, zero, zero)).sum(-1).detach()
    scale = e.detach().abs() + 1.0
    assert float((de_dt / scale).max()) <= 1e-5
    assert float((de_dt / scale).min()) < -1e-3  # it dissipates, it is not merely conservative
    # the Coriolis terms do no work and the damping dissipates, for any ν
    nu = x[:, -len(m.config.nu_names):].detach()
    mass = m.field.mass()
    assert torch.allclose((nu * m.field.coriolis(nu, mass)).sum(-1), torch.zeros(512), atol=1e-4)
    assert bool((mass > m.field.m_rb).all())
    c = m.field.coriolis_matrix(nu, mass)
    assert torch.allclose(c, -c.transpose(1, 2))
    assert torch.allclose((c @ nu[:, :, None])[:, :, 0], m.field.coriolis(nu, mass), atol=1e-5)
    weight = torch.rsqrt(mass)[:, None] * torch.rsqrt(mass)[None, :]
    assert torch.allclose(((c * weight) ** 2).sum((1, 2)), m.field.coriolis_norm2(nu, mass), rtol=1e-4)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forecast_energy_falls_without_input(variant, seed, sim_ds):
    """Along RK4 forecasts (the model's own step) with zero command the energy never rises beyond rounding: 200
    steps from 128 random states of one random model a seed."""
    n = 128
    m = random_model(variant, sim_ds, seed, gain=5.0)
    x = random_states(variant, sim_ds, n, seed)
    zero = torch.zeros(n, 3)
    with torch.no_grad():
        e0 = m.field.energy(x)
        scale = e0.abs() + 1.0
        for _ in range(200):
            x = m.step(x, zero, zero)
            e1 = m.field.energy(x)
            assert float(((e1 - e0) / scale).max()) <= 1e-5
            e0 = e1


@pytest.mark.parametrize(("variant", "seed"), [("6dof", 0), ("attitude", 1)])
def test_forecast_stays_bounded_under_bounded_commands(variant, seed, sim_ds):
    """Under random commands inside the actuator ranges a 1000-step forecast stays finite and does not grow: its
    velocities' peak over the last quarter is within 2x the first quarter's (a stationary response; one that grows,
    even linearly, gives 4x). 128 random states of one random model."""
    n = 128
    m = random_model(variant, sim_ds, seed, gain=5.0)
    x = random_states(variant, sim_ds, n, seed)
    act = sim_ds.vehicle.actuators
    amax = torch.tensor([act.thrust.max, act.elevator.max, act.rudder.max])
    g = torch.Generator().manual_seed(seed)
    prev = torch.zeros(n, 3)
    peaks = []
    with torch.no_grad():
        for _ in range(1000):
            a = (torch.rand(n, 3, generator=g) * 2 - 1) * amax
            x, prev = m.step(x, a, prev), a
            peaks.append(float(x[:, -len(m.config.nu_names):].abs().max()))
    assert np.isfinite(peaks).all()
    assert max(peaks[750:]) <= 2.0 * max(peaks[:250]), (max(peaks[:250]), max(peaks[750:]))


def test_zero_command_gives_zero_control_force(sim_ds):
    m = random_model("6dof", sim_ds, 0)
    x = random_states("6dof", sim_ds, 32, 0)
    zero = torch.zeros(32, 3)
    f = m.features(x, zero, zero)
    # with the command zero only C, D and g act: M ν̇ = −C ν − D ν − g
    with torch.no_grad():
        out = m(f)
    assert torch.isfinite(out).all()
    a = torch.full((32, 3), 0.1)
    with torch.no_grad():
        assert not torch.allclose(m(m.features(x, a, a)), out)


def test_the_fin_force_grows_as_u_abs_u_and_never_on_the_surge(sim_ds):
    """The fins' lift is Prestero's k u|u| δ: the 6dof model's fin force at speed u is ℓ(u|u| / u_ref²) times one
    force of the commands, nothing on the surge (a lift on the surge that grew with u|u| would feed the speed it
    grows with), and bounded however fast the forecast goes (|ℓ| <= LIFT_CAP)."""
    m = random_model("6dof", sim_ds, 0)
    field = m.field
    a = torch.tensor([[0.0, 0.2, -0.1]]).repeat(4, 1)  # no thrust: the fins alone
    with torch.no_grad():
        held = m.held(a, a)
    assert torch.count_nonzero(held.lift_force[:, 1:]) > 0
    assert torch.equal(held.lift_force[:, 0], torch.zeros(4))
    u_ref = float(field.speed_unit)
    nu = torch.zeros(4, 6)
    nu[:, 0] = torch.tensor([1.0, 2.0, -1.0, 100.0]) * u_ref
    trig = m._trig(torch.zeros(4, 3))
    z_u = (nu[:, 0:1] - m.in_mean[0]) / m.in_std[0]
    no_lift = held._replace(lift_force=torch.zeros_like(held.lift_force))
    with torch.no_grad():
        fins = field.mass() * (field.acceleration(nu, trig, z_u, m.in_std[:6], held)
                               - field.acceleration(nu, trig, z_u, m.in_std[:6], no_lift))  # fmt: skip
    ell = fins[:, 1:].norm(dim=-1) / held.lift_force[0, 1:].norm()
    assert float(ell[1] / ell[0]) == pytest.approx(4.0, rel=0.05)  # u|u|, twice the speed
    assert torch.allclose(fins[2], -fins[0], rtol=1e-4, atol=1e-6)  # astern the lift reverses
    assert float(ell[3]) == pytest.approx(LIFT_CAP, rel=1e-3)  # 100 u_ref: held at the cap
    assert float(lift_factor(torch.tensor(1e9))) == pytest.approx(LIFT_CAP)


def test_the_propellers_speed_dependence_stays_in_the_surge_and_roll_rows(sim_ds):
    """The propeller's gains read the surge speed (a proxy of its lagged state) but act only in the surge and roll
    rows: at a thrust with the fins neutral, a change of speed changes τ there and nowhere else (where a thrust gain
    of the speed also fed pitch, faster runs' pitch trim drifted)."""
    m = random_model("6dof", sim_ds, 1)
    field = m.field
    a = torch.zeros(2, 3)
    a[:, 0] = m.in_mean[6] + m.in_std[6]  # a thrust of the data, the fins neutral (no lift)
    nu = torch.zeros(2, 6)
    nu[:, 0] = torch.tensor([0.5, 2.0]) * float(field.speed_unit)  # pure surge: C(ν)ν = 0, D's diagonal in surge
    z_u = (nu[:, 0:1] - m.in_mean[0]) / m.in_std[0]
    with torch.no_grad():
        held = m.held(a, a)
        held = held._replace(damping=torch.zeros_like(held.damping))  # the learned couplings, which read |u|, off
        change = (field.acceleration(nu, m._trig(torch.zeros(2, 3)), z_u, m.in_std[:6], held).diff(dim=0)[0]).abs()
    assert float(change[3]) > 0.0  # roll: the propeller's torque of the speed
    assert float(change[[1, 2, 4, 5]].max()) <= 1e-6 * float(change[[0, 3]].max())


def test_the_6dof_damping_reads_no_command(sim_ds):
    """The 6dof damping network reads no command (the thrust's speed enters D through |u|; a damping of the fin
    commands made the yaw damping depend on the rudder's sign): a change of thrust or of a fin command leaves every
    damping matrix as it was. The attitude damping reads the commands: a change of a fin command changes it."""
    a = torch.tensor([[1.0, 0.1, -0.1], [5.0, 0.1, -0.1], [1.0, -0.2, -0.1], [1.0, 0.1, 0.3]])
    with torch.no_grad():
        d6 = random_model("6dof", sim_ds, 2).held(a, a).damping
        da = random_model("attitude", sim_ds, 2).held(a, a).damping
    assert float(d6.abs().max()) > 0.0
    for k in (1, 2, 3):
        assert torch.equal(d6[0], d6[k])
        assert not torch.allclose(da[0], da[k])


@pytest.mark.parametrize("variant", ["6dof", "attitude"])
def test_the_export_form_is_the_same_field(variant, sim_ds):
    """`export_form` (the exported graphs' form): the 6dof damping kept as one row and D ν one matmul, the same
    step as the trained model's to fp32 rounding; the attitude model (whose damping reads the commands) as it is."""
    m = random_model(variant, sim_ds, 3)
    e = export_form(m)
    x = random_states(variant, sim_ds, 64, 1)
    g = torch.Generator().manual_seed(2)
    a, ap = ((torch.rand(64, 3, generator=g) - 0.5) * torch.tensor([20.0, 0.4, 0.4]) for _ in range(2))
    with torch.no_grad():
        rows = e.held(a, ap).damping.shape[0]
        want, got = m.step(x, a, ap), e.step(x, a, ap)
    assert rows == (1 if variant == "6dof" else 64) and m.held(a, ap).damping.shape[0] == 64
    scale = want.abs().amax(0) + 1e-6
    assert float(((got - want).abs() / scale).max()) < 1e-5
    if variant == "attitude":
        assert torch.equal(got, want)
    # its one-row terms repeated and split as training's are: the same accelerations
    from export.fossen import FossenField

    def accelerations(model: Pinn, terms, rows: int) -> torch.Tensor:  # type: ignore[no-untyped-def]
        n = model.field.n
        nu, trig = x[:rows, -n:], torch.rand(rows, 4, generator=torch.Generator().manual_seed(5))
        return model.field.acceleration(nu, trig, torch.zeros(rows, 1), model.in_std[:n], terms)

    with torch.no_grad():
        for pick, rows in ((lambda mm: FossenField.repeat_terms(mm.held(a[::4], ap[::4]), 4), 64),
                           (lambda mm: FossenField.split_terms(mm.held(a, ap), 2)[1], 32)):  # fmt: skip
            want, got = accelerations(m, pick(m), rows), accelerations(e, pick(e), rows)
            assert float(((got - want).abs() / (want.abs().amax(0) + 1e-6)).max()) < 1e-5
            assert variant == "6dof" or torch.equal(got, want)


def test_the_lift_reference_is_the_training_datas_rms_speed(sim_ds):
    """u_ref (6dof) is the RMS surge speed of the training split, T_ref (attitude) its RMS thrust command in the
    commands' unit: the lift law is scaled to the data, not to a built-in vehicle."""
    tr = trajectories(sim_ds, "train", "6dof")
    u = tr.x[..., 6].reshape(-1)
    m6 = random_model("6dof", sim_ds, 0)
    assert float(m6.field.speed_unit) == pytest.approx(float(np.sqrt(np.mean(u.astype(np.float64) ** 2))), rel=1e-3)
    ma = random_model("attitude", sim_ds, 0)
    thrust = trajectories(sim_ds, "train", "attitude").a[..., 0].reshape(-1).astype(np.float64)
    t_ref = float(ma.field.speed_unit * ma.action_scale()[0])
    assert t_ref == pytest.approx(float(np.sqrt(np.mean(thrust**2))), rel=1e-3)


def test_the_attitude_models_speed_is_the_thrusts_lift_factor(sim_ds):
    """Without the surge speed the thrust command stands in for it (the steady u|u| ∝ T): the force is
    σ_τ (G₀(δ) + ℓ(T / T_ref) G₁(δ)) ã, gains of the fin commands only, so at fixed fins it is a combination of
    1, T, ℓ and ℓ T (checked at a fifth thrust from four), and held at the cap's slope past LIFT_CAP T_ref."""
    m = random_model("attitude", sim_ds, 0)
    t_ref = float(m.field.speed_unit * m.action_scale()[0])
    thrust = torch.tensor([0.0, 0.3, 0.7, 1.2, 2.0, 1e3, 2e3]) * t_ref
    a = torch.stack([thrust, torch.full_like(thrust, 0.2), torch.full_like(thrust, -0.1)], -1)
    with torch.no_grad():
        force = m.held(a, a).force.double()
    t = thrust.double() / t_ref
    ell = lift_factor(t)
    basis = torch.stack([torch.ones_like(t), t, ell, ell * t], -1)
    coef = torch.linalg.lstsq(basis[:4], force[:4]).solution
    assert torch.allclose(basis[4] @ coef, force[4], rtol=1e-3, atol=1e-5 * float(force[:5].abs().max()))
    assert float((force[6] / force[5]).mean()) == pytest.approx(2.0, rel=1e-2)  # ℓ held: linear in T


def test_config_needs_attitude_inputs():
    with pytest.raises(ConfigError, match="attitude_inputs"):
        PinnConfig(model="fossen", attitude_inputs=False)
    with pytest.raises(ConfigError, match="model="):
        PinnConfig(model="gru")


def test_checkpoint_round_trip(sim_ds, tmp_path):
    m = random_model("attitude", sim_ds, 3)
    path = save_checkpoint(tmp_path / "f.pt", m, dataset={}, train_config={}, epoch=1)
    back = load_checkpoint(path).model
    assert back.config.model == "fossen"
    x = random_states("attitude", sim_ds, 16, 0)
    a = torch.full((16, 3), 0.2)
    with torch.no_grad():
        assert torch.equal(back.step(x, a, a), m.step(x, a, a))


def test_prior_sets_added_mass_and_damping(sim_ds):
    hp = HydroParams.from_vehicle(sim_ds.vehicle)
    prior = {"added_mass": list(hp.added_mass), "linear_damping": list(hp.linear_damping),
             "quadratic_damping": list(hp.quadratic_damping)}  # fmt: skip
    c = PinnConfig(variant="6dof", model="fossen", substeps=2, dt_s=sim_ds.dt_s)
    m = Pinn(c, *fit_scaling(c, trajectories(sim_ds, "train", "6dof"), sim_ds.vehicle), vehicle=sim_ds.vehicle,
             prior=prior)  # fmt: skip
    d = m.field.describe()
    floor = m.field.mass_floor.tolist()
    for got, want, extra in zip(d["added_mass"], hp.added_mass, floor, strict=True):
        assert got == pytest.approx(max(want, 1e-3 * 0.055) + extra, rel=1e-3)
    assert d["quadratic_damping"] == pytest.approx(list(hp.quadratic_damping), rel=1e-3)
    # the linear damping starts at the prior plus the floor (DAMPING_FLOOR of its unit)
    unit = m.field.damping_unit.tolist()
    for got, want, u in zip(d["linear_damping"], hp.linear_damping, unit, strict=True):
        assert got == pytest.approx(want + 1e-3 * u, rel=1e-3)


def test_state_rate_uses_the_kinematics(sim_ds):
    """The fossen model's ẋ is eq (1)/(3) for η and its own ν̇ (the rollout is the mlp model's)."""
    for variant in VARIANTS:
        m = random_model(variant, sim_ds, 0)
        x = random_states(variant, sim_ds, 8, 0)
        a = torch.full((8, 3), 0.1)
        with torch.no_grad():
            r = m.rate(x, a, a)
        if variant == "6dof":
            assert torch.allclose(r[:, :6], eta_rate(x[:, :6], x[:, 6:]))
        else:
            assert torch.allclose(r[:, :3], attitude_rate(x[:, :3], x[:, 3:]))


@pytest.mark.parametrize("variant", VARIANTS)
def test_a_steps_shared_command_terms_change_nothing(variant, sim_ds):
    """`Pinn.held`: the terms that read the commands only, computed once a step, give the RK4 step of the field
    evaluated afresh at every stage; for a single model and for an ensemble (each member its own terms)."""
    from export.model import PinnEnsemble
    from runtime.core.integrators import rk4_step

    members = [random_model(variant, sim_ds, s) for s in (0, 1)]
    x = random_states(variant, sim_ds, 16, 0)
    g = torch.Generator().manual_seed(0)
    a, ap = torch.rand(16, 3, generator=g), torch.rand(16, 3, generator=g)
    for model in (members[0], PinnEnsemble(members).eval()):
        with torch.no_grad():
            shared = model.step(x, a, ap)
            both, h, fresh = torch.cat([a, ap], -1), model.config.dt_s / model.config.substeps, x
            for _ in range(model.config.substeps):
                fresh = rk4_step(lambda s, aa, m=model: m.rate(s, aa[:, :3], aa[:, 3:]), fresh, both, h)
        assert torch.allclose(shared, fresh, rtol=1e-6, atol=1e-6)
        assert float(shared.abs().max()) > 0.0


@pytest.mark.parametrize("variant", VARIANTS)
def test_a_command_held_constant_over_the_data_keeps_the_forces_at_the_datas_scale(variant, sim_ds):
    """A sysid flight at one rpm: the thrust's std over the data is ~0. The command unit of τ = σ_τ G ã is floored
    at ACTION_SCALE_FLOOR of its RMS (ã of a constant command ≤ 25, not ~10⁶), so a random model's first step
    stays of the data's size and a training epoch's loss is finite."""
    from export.model import ACTION_SCALE_FLOOR
    from export.training import TrainConfig, Trainer
    from runtime.core.dataset import Dataset

    arrays = {k: v.copy() for k, v in sim_ds.arrays.items()}
    for key in ("action", "action_prev"):
        if key in arrays:
            arrays[key][..., 0] = 15.0  # N, over every sample of every run
    ds = Dataset(header=sim_ds.header, arrays=arrays)
    c = PinnConfig(variant=variant, model="fossen", hidden_layers=2, width=16, substeps=1, dt_s=ds.dt_s)
    tr = trajectories(ds, "train", variant)
    torch.manual_seed(0)
    m = Pinn(c, *fit_scaling(c, tr, ds.vehicle), vehicle=ds.vehicle)
    scale = m.action_scale()
    assert float(scale[0]) >= ACTION_SCALE_FLOOR * 15.0 * (1 - 1e-6) and float(m.in_std[m._action_index][0]) < 1e-2
    n_state = c.n_state
    x = torch.as_tensor(tr.x[:, :-1].reshape(-1, n_state), dtype=torch.float32)
    a = torch.as_tensor(tr.a[:, :-1].reshape(-1, 3), dtype=torch.float32)
    ap = torch.as_tensor(tr.a_prev[:, :-1].reshape(-1, 3), dtype=torch.float32)
    with torch.no_grad():
        nxt = m.step(x, a, ap)
    nu = slice(n_state - len(c.nu_names), n_state)
    assert float((nxt[:, nu] - x[:, nu]).abs().max()) < 10.0 * float(x[:, nu].abs().max())
    res = Trainer(c, TrainConfig(steps=2, epochs=1, batch_size=64, seed=0), ds).run(progress=False)
    assert res.epochs_done == 1 and np.isfinite(res.history[-1]["loss"])
