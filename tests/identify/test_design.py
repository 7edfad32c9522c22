"""Drop-test design: the Fisher information of a schedule against an independent
construction, the criterion's gradient against finite differences, schedules within
their actuator limits and envelope when flown again, sensor choice, bad input, the
`[controls]` round trip and the validation by simulation (manual)."""

import itertools
import math
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax._toml import load_toml, loads_toml
from kitejax.config._scenario import scenario_from_doc
from kitejax.identify._design_sensors import choose_sensors, sensor_table

SYSTEM = "data/systems/canopy_payload.toml"
SENSORS = """
[sensors.gyro]
kind = "angular_rate"
rate = 20.0
sigma = [0.00873, 0.00873, 0.00873]
[sensors.gyro.sensor]
position = [1.1, 0.05, 0.0]
[sensors.gnss_vel]
kind = "velocity_ned"
rate = 10.0
sigma = [0.08, 0.08, 0.1]
latency = 0.1
[sensors.baro]
kind = "altitude"
rate = 10.0
sigma = [0.5]
"""
FREE = ["lambda_11", "lambda_26", "lambda_33"]
T = 3.0


ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def setup():
    doc = load_toml(ROOT / SYSTEM)
    system = kj.load_system(doc)
    y0, _, _, _ = scenario_from_doc(system, doc)
    # a swinging release, so that the apparent masses act from the start
    y0 = system.initial_state(
        position_ned=np.array([0.0, 0.0, -1000.0]),
        seed_angles=np.deg2rad([15.0, 5.0, 0.0]),
        velocity_ned=np.array([-1.4, 17.9, 4.5]),
    )
    suite = kj.parse_sensors(loads_toml(SENSORS, "sensors"))
    problem = kj.design_problem(system, y0, T, suite, FREE)
    space = kj.ScheduleSpace.uniform(T, 4, delta_delta_limits=(-0.1, 0.1))
    return system, np.asarray(y0), suite, problem, space


def _u(space):
    rng = np.random.default_rng(3)
    return jnp.asarray(rng.normal(0.0, 0.8, (2, len(space.ts) - 1)))


def test_information_matches_virtual_sensors_by_differences(setup):
    """M = J^T J against central differences of the noise-free virtual sensors of
    `make_virtual_log` (adaptive Tsit5 at rtol 1e-10: independent of the design's
    fixed-step RK4, sample layout and forward-mode derivatives)."""
    system, y0, suite, problem, space = setup
    controls = space.controls(_u(space))
    M = sum(np.asarray(m) for m in kj.sensor_informations(problem, controls))
    values = np.asarray(system.get_parameters(FREE))
    cols = []
    for i, v in enumerate(values):
        h = 1e-4 * abs(v)
        outs = []
        for sgn in (1.0, -1.0):
            sys_i = system.with_parameters([FREE[i]], jnp.asarray([v + sgn * h]))
            _, truth = kj.make_virtual_log(
                sys_i, y0, 0.0, T, suite, controls=controls, keep_clean=True,
                rtol=1e-10, atol=1e-12,
            )  # fmt: skip
            outs.append(
                np.concatenate(
                    [
                        (truth["clean"][s.name][1] / np.asarray(s.sigma)).ravel()
                        for s in suite.sensors
                    ]
                )
            )
        cols.append((outs[0] - outs[1]) / (2 * h))
    J = np.stack(cols, axis=1)
    M_fd = J.T @ J
    assert M.shape == (3, 3)
    np.testing.assert_allclose(M, M_fd, rtol=2e-3, atol=2e-3 * np.abs(M_fd).max())
    # and the predicted standard errors are the inverse's diagonal
    pred = kj.predicted_uncertainty(problem, controls)
    np.testing.assert_allclose(pred.std, np.sqrt(np.diag(np.linalg.inv(M_fd))), rtol=5e-3)


def test_criterion_gradient_matches_central_differences(setup):
    system, _, _, problem, space = setup
    draws = kj.prior_draws(problem, 1, 0.1, seed=2)
    objective = kj.identify._design.design_objective(problem, space, "d", draws)
    vg = jax.jit(jax.value_and_grad(objective, has_aux=True))
    u = _u(space)
    (_, _), g = vg(u)
    rng = np.random.default_rng(0)
    for _ in range(2):
        e = jnp.asarray(rng.normal(size=u.shape))
        e = e / jnp.linalg.norm(e)
        h = 1e-4
        (fp, _), _ = vg(u + h * e)
        (fm, _), _ = vg(u - h * e)
        fd = (float(fp) - float(fm)) / (2 * h)
        an = float(jnp.sum(g * e))
        assert abs(an - fd) <= 1e-4 * max(1.0, abs(fd)), (an, fd)
        assert abs(an) > 1e-6  # the schedule does move the criterion


def test_schedule_limits_hold_by_construction():
    space = kj.ScheduleSpace.uniform(
        10.0, 11, delta_limits=(0.0, 0.4), delta_delta_limits=(-0.1, 0.1),
        delta_rate=0.2, delta_delta_rate=0.05,
    )  # fmt: skip
    rng = np.random.default_rng(1)
    for scale in (0.1, 3.0, 30.0):
        u = jnp.asarray(rng.normal(0.0, scale, (2, 10)))
        c = space.controls(u)
        ts = np.linspace(-1.0, 11.0, 2401)
        v = np.asarray(jax.vmap(c)(jnp.asarray(ts)))
        assert v[:, 0].min() >= 0.0 and v[:, 0].max() <= 0.4
        assert v[:, 1].min() >= -0.1 and v[:, 1].max() <= 0.1
        rate = np.abs(np.diff(v, axis=0)) / np.diff(ts)[:, None]
        assert rate[:, 0].max() <= 0.2 * (1 + 1e-9)
        assert rate[:, 1].max() <= 0.05 * (1 + 1e-9)


def test_controls_table_round_trips_through_the_system_loader(repo_root, tmp_path):
    space = kj.ScheduleSpace.uniform(8.0, 5)
    u = np.random.default_rng(4).normal(size=(2, 4))
    text = (repo_root / SYSTEM).read_text()
    head = text.split("[controls]")[0]
    tail = text.split("[simulate]")[1]
    path = tmp_path / "sys.toml"
    path.write_text(head + space.to_toml(u) + "\n[simulate]" + tail)
    doc = load_toml(path)
    system = kj.load_system(doc)
    _, _, _, controls = scenario_from_doc(system, doc)
    want = np.asarray(space.values(jnp.asarray(u)))
    for k, t in enumerate(space.ts):
        np.testing.assert_allclose(np.asarray(controls(t)), want[:, k], atol=1e-6)


def test_designed_schedule_flown_again_honours_limits_and_envelope(setup):
    """A few Adam steps with a tight bank limit; the best schedule, flown again by
    `kitejax.simulate` (adaptive), stays within the actuator limits and the envelope,
    and the reported margins agree with that independent flight."""
    system, y0, suite, _, space = setup
    env = kj.Envelope(bank=math.radians(25.0), min_altitude=900.0,
                      airspeed=(5.0, 25.0))  # fmt: skip
    problem = kj.design_problem(system, y0, T, suite, FREE, envelope=env)
    res = kj.optimise_schedule(problem, space, steps=3, learning_rate=0.3)
    assert len(res.history) == 4
    assert min(h[0] for h in res.history) <= res.history[0][0]
    ts = np.linspace(0.0, T, 301)
    traj = kj.simulate(system, jnp.asarray(y0), 0.0, T, ts=jnp.asarray(ts),
                       controls=res.controls, rtol=1e-9, atol=1e-11)  # fmt: skip
    out = jax.vmap(lambda t, y: system.outputs(t, y, res.controls))(traj.ts, traj.ys)
    bank = np.abs(np.asarray(out["seed_angles"])[:, 1])
    alt = np.asarray(out["altitude"])
    v = np.asarray(out["airspeed"])
    assert bank.max() < math.radians(25.0)
    assert alt.min() > 900.0 and 5.0 < v.min() and v.max() < 25.0
    m = res.designed.margins
    assert m["bank"] == pytest.approx(math.radians(25.0) - bank.max(), abs=2e-3)
    assert m["airspeed max"] == pytest.approx(25.0 - v.max(), abs=2e-2)
    u_vals = np.asarray(jax.vmap(res.controls)(jnp.asarray(ts)))
    assert u_vals[:, 0].min() >= 0.0 and u_vals[:, 0].max() <= 0.5
    assert np.abs(u_vals[:, 1]).max() <= 0.1
    rate = np.abs(np.diff(u_vals, axis=0)) / np.diff(ts)[:, None]
    assert rate[:, 0].max() <= 0.6 + 1e-9 and rate[:, 1].max() <= 0.3 + 1e-9


def test_sensor_table_and_greedy_choice(setup):
    """Removing a sensor never shrinks a bound; the greedy choice keeps the budget
    and its first pick is the best single sensor per cost (brute force)."""
    _, _, _, problem, space = setup
    controls = space.controls(_u(space))
    table = sensor_table(problem, controls)
    for s in table["sensors"]:
        assert all(
            w >= a * (1 - 1e-9)
            for w, a in zip(table["without"][s], table["all"], strict=True)
        )
    costs = {"gyro": 1.0, "gnss_vel": 2.0, "baro": 0.5}
    choice = choose_sensors(problem, controls, costs, 2.5)
    assert choice.cost <= 2.5 and choice.chosen
    Ms = dict(zip(table["sensors"],
                  (np.asarray(m) for m in kj.sensor_informations(problem, controls)),
                  strict=True))  # fmt: skip
    S = np.diag(problem.scales)

    def crit(names):
        M = sum((Ms[n] for n in names), np.zeros((3, 3)))
        return -np.linalg.slogdet(S @ M @ S + 1e-6 * np.eye(3))[1]

    base = crit([])
    first = max(costs, key=lambda s: (base - crit([s])) / costs[s])
    assert choice.chosen[0] == first
    # the greedy set is one of the affordable subsets
    feasible = [c for r in range(1, 4) for c in itertools.combinations(costs, r)
                if sum(costs[n] for n in c) <= 2.5]  # fmt: skip
    assert tuple(sorted(choice.chosen)) in {tuple(sorted(c)) for c in feasible}


def test_bad_input(setup):
    system, y0, suite, problem, space = setup
    with pytest.raises(ValueError, match="unknown parameter name.*lambda_99"):
        kj.design_problem(system, y0, T, suite, ["lambda_11", "lambda_99"])
    with pytest.raises(ValueError, match="free parameter set is empty"):
        kj.design_problem(system, y0, T, suite, [])
    with pytest.raises(ValueError, match="named twice"):
        kj.design_problem(system, y0, T, suite, ["lambda_11", "lambda_11"])
    with pytest.raises(ValueError, match="duration must be > 0"):
        kj.design_problem(system, y0, 0.0, suite, FREE)
    with pytest.raises(ValueError, match="delta_limits must be .low, high."):
        kj.ScheduleSpace.uniform(3.0, 4, delta_limits=(0.5, 0.0))
    with pytest.raises(ValueError, match="delta_rate must be > 0"):
        kj.ScheduleSpace.uniform(3.0, 4, delta_rate=-1.0)
    with pytest.raises(ValueError, match="start delta = 0.9 is outside"):
        kj.ScheduleSpace.uniform(3.0, 4, start=(0.9, 0.0))
    with pytest.raises(ValueError, match="Envelope.airspeed must be"):
        kj.Envelope(airspeed=(20.0, 5.0))
    with pytest.raises(ValueError, match="criterion must be 'd', 'a' or"):
        kj.optimise_schedule(problem, space, criterion="lambda_66", steps=0)
    with pytest.raises(ValueError, match="tension limit needs a tethered"):
        kj.design_problem(system, y0, T, suite, FREE,
                          envelope=kj.Envelope(tension=(0.0, 1e4)))  # fmt: skip


@pytest.mark.parametrize(
    "free, extra, message",
    [
        ("lambda_99", [], "unknown parameter name"),
        ("lambda_11", ["--delta-limits", "0.5", "0.1"], "--delta-limits must be MIN MAX"),
        ("lambda_11", ["--duration", "-1"], "--duration must be > 0"),
        ("lambda_11", ["--candidates", "x.toml"], "--candidates and --budget go"),
    ],
)
def test_cli_bad_input_exit_2(repo_root, tmp_path, free, extra, message):
    """Bad input: exit code 2 and one line on stderr (no traceback)."""
    import contextlib
    import io

    from kitejax.cli._main import main

    sensors = tmp_path / "s.toml"
    sensors.write_text(SENSORS)
    args = ["design", str(repo_root / SYSTEM), "--free", free, "--sensors",
            str(sensors), "--duration", "3", "--out", str(tmp_path / "out")]  # fmt: skip
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(args + extra)
    assert code == 2
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0], lines


@pytest.mark.slow
def test_cli_writes_schedule_table_and_figure(repo_root, tmp_path):
    sensors = tmp_path / "s.toml"
    sensors.write_text(SENSORS)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "kitejax.cli", "design", str(repo_root / SYSTEM),
           "--free", "lambda_11", "lambda_33", "--sensors", str(sensors),
           "--duration", "2", "--breakpoints", "3", "--steps", "1", "--out", str(out),
           "--quiet"]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=repo_root, timeout=1800)
    assert p.returncode == 0, p.stderr
    assert "SE designed" in p.stdout and "lambda_33" in p.stdout
    for f in ("controls.toml", "schedule.png", "design.json"):
        assert (out / f).is_file()
    doc = loads_toml((out / "controls.toml").read_text(), "controls.toml")
    sec = doc.section("controls")
    assert sec.get_str("kind") == "schedule"


@pytest.mark.manual
def test_validation_by_simulation_n30(repo_root, monkeypatch):
    """The acceptance: over 30 noise realisations each, the realised scatter of every
    freed lambda_ij is within +-30 % of its predicted standard error, and the
    designed schedule's worst standard error is at least 3x smaller than the
    bundled schedule's (same duration, sensors and noise)."""
    monkeypatch.chdir(repo_root)
    sys.path.insert(0, str(repo_root / "experiments"))
    import design_drop_test

    rows = design_drop_test.main(["--n", "30", "--duration", "60"])
    for label in ("designed", "bundled"):
        pred = np.array(rows[label]["predicted"])
        real = np.array(rows[label]["realised"])
        assert np.all(np.abs(real / pred - 1.0) <= 0.3), (label, real / pred)
    assert max(rows["bundled"]["predicted"]) >= 3 * max(rows["designed"]["predicted"])
