"""canopy-payload system files: the bundled file loads and matches the Python build;
bad files give ConfigErrors naming file:line, key and value; the CLI commands run."""

import json
import pathlib

import equinox as eqx
import numpy as np
import pytest

import kitejax as kj
from kitejax._toml import ConfigError, loads_toml
from kitejax.cli._main import main
from kitejax.config._canopy_io import load_case

FILE = str(
    pathlib.Path(__file__).resolve().parents[2] / "data/systems/canopy_payload.toml"
)


@pytest.fixture(scope="module")
def text():
    return pathlib.Path(FILE).read_text()


def _load(text, path="bad.toml"):
    return kj.load_system(loads_toml(text, path))


def test_bundled_file_loads_and_matches_python(text):
    from ..systems.test_canopy import ram_air

    sysm = _load(text, FILE)
    ref = ram_air()
    for name in ["mass", "r_c[0]", "J_xx", "J_yy", "J_zz", "lambda_11", "lambda_26",
                 "lambda_45", "C_x[const]", "C_x[a1]", "C_x[d1]", "C_x[b2]", "C_y[const]",
                 "C_z[b1]", "C_z[dd1]", "m_x[b1]", "m_z[const]", "m_z[a1]", "S", "L",
                 "r_D[0]"]:  # fmt: skip
        # (m_x[dd1] differs: the Python test article has its own turn moment.)
        a = float(sysm.get_parameters([name])[0])
        b = float(ref.get_parameters([name])[0])
        np.testing.assert_allclose(a, b, rtol=1e-12, err_msg=name)
    case = load_case(loads_toml(text, FILE))
    assert case.t1 == 240.0 and case.n_save == 1201
    np.testing.assert_allclose(np.asarray(case.y0[:3]), [0, 0, -1000.0])
    np.testing.assert_allclose(np.asarray(case.controls(60.0)), [0.0, 0.06])


def _replace(text, old, new):
    assert old in text, old
    return text.replace(old, new, 1)


@pytest.mark.parametrize(
    "old,new,match",
    [
        ("mass = 6.0", "mass = -6.0", r"bad.toml:\d+ key 'canopy.mass': must be > 0"),
        ("lambda_22 = 17.97", "lambda_22 = -500.0",
         r"bad.toml.*\[apparent_mass\].*not positive definite"),
        ("lambda_22 = 17.97", "lambda_22 = 17.97\nlambda_13 = 1.0",
         r"lambda_13 is zero by symmetry in the one-plane preset"),
        ("lambda_22 = 17.97", "lambda_77 = 1.0", r"key 'apparent_mass.lambda_77'"),
        ('preset = "one-plane"', 'preset = "three-plane"', r"must be one of"),
        ("a1 = -1.0", "a5 = -1.0",
         r"key 'aero.C_x.a5': monomial 'a5' is not in the wind-kite paper's C_x "
         r"structure"),
        ("a1 = -1.0", "x1 = -1.0", r"key 'aero.C_x.x1': bad monomial name 'x1'"),
        ("S = 30.0", "S = 0.0", r"key 'aero.S': must be > 0, got 0.0"),
        ("S = 30.0", "S = 30.0\nspan = 8.0", r"unknown key 'span'"),
        ('model = "isa"', 'model = "mars"', r"key 'atmosphere.model': must be one of"),
        ("heights = [0.0, 10.0", "heights = [10.0, 0.0",
         r"bad.toml:\d+ key 'wind.heights'"),
        ("position_ned = [0.0, 0.0, -1000.0]\nseed_angles_deg = [10.0",
         "position_ned = [0.0, 0.0, 5.0]\nseed_angles_deg = [10.0",
         r"key 'initial.position_ned': the koush must start above the ground"),
        ("ts = [0.0, 20.0, 21.0", "ts = [0.0, 20.0, 19.0",
         r"key 'controls.ts'"),
        ("t1 = 240.0", "t1 = -1.0", r"key 'simulate.t1': must be > 0"),
        ('kind = "rigid"', 'kind = "blob"', r"key 'payload.kind': must be one of"),
        ("[trim]", "[trimm]", r"unknown top-level table or key 'trimm'"),
        ("inertia = [43.5, 161.5, 129.5, 0.0, 0.0, 0.0]", "inertia = [43.5, 161.5]",
         r"key 'canopy.inertia': expected 6 numbers"),
    ],
)  # fmt: skip
def test_bad_files(text, old, new, match):
    with pytest.raises(ConfigError, match=match):
        _load(_replace(text, old, new))


def test_fit_table_is_skipped(text):
    sysm = _load(text + '\n[fit]\nfree = ["lambda_11"]\nanything = 3\n')
    assert isinstance(sysm, kj.CanopyPayload)
    # The [fit] table (the CLI's) changes nothing in the system: every parameter and
    # the structure equal those of the file without it.
    plain = _load(text)
    assert bool(eqx.tree_equal(sysm, plain))
    assert float(sysm.get_parameters(["lambda_11"])[0]) == 82.03


_RIGID_PAYLOAD = (
    'kind = "rigid"\nmass = 100.0\nposition = [0.4, 0.0, 0.0]\n'
    "inertia_cm = [4.17, 7.4, 7.4, 0.0, 0.0, 0.0]\n"
)


def _controls_table(text, body):
    a = text.index("[controls]")
    b = text.index("[simulate]")
    return text[:a] + "[controls]\n" + body + "\n" + text[b:]


def test_point_payload_and_constant_or_no_controls(text):
    pt = 'kind = "point"\nmass = 100.0\nposition = [0.4, 0.0, 0.2]\n'
    point = _replace(text, _RIGID_PAYLOAD, pt)
    point = _controls_table(point, 'kind = "constant"\ndelta = 0.2\ndelta_delta = -0.05')
    sysm = _load(point)
    # Canopy (6 kg at -4.5 m, inertia about O) + a point mass at (0.4, 0, 0.2).
    np.testing.assert_allclose(float(sysm.body.mass), 106.0, rtol=1e-15)
    np.testing.assert_allclose(
        np.asarray(sysm.body.r_c), [(-27.0 + 40.0) / 106.0, 0.0, 20.0 / 106.0]
    )
    x, z = 0.4, 0.2
    np.testing.assert_allclose(
        np.asarray(sysm.body.inertia),
        [43.5 + 100 * z * z, 161.5 + 100 * (x * x + z * z), 129.5 + 100 * x * x,
         0.0, 100 * x * z, 0.0],
        rtol=1e-14,
    )  # fmt: skip
    case = load_case(loads_toml(point, "p.toml"))
    for t in (0.0, 55.0):
        np.testing.assert_allclose(np.asarray(case.controls(t)), [0.2, -0.05])
    assert case.controls.jump_times() is None
    # A point payload has no inertia of its own: inertia_cm is an unknown key.
    with pytest.raises(ConfigError, match=r"unknown key 'inertia_cm'"):
        _load(_replace(text, 'kind = "rigid"', 'kind = "point"'))
    none = _controls_table(text, 'kind = "none"')
    assert load_case(loads_toml(none, "n.toml")).controls is None
    with pytest.raises(ConfigError, match=r"unknown key 'delta'"):
        load_case(loads_toml(_controls_table(text, 'kind = "none"\ndelta = 0.1'), "n"))


def test_other_presets(text):
    axi = _replace(
        text,
        'preset = "one-plane"\nlambda_11 = 82.03\nlambda_12 = -14.26\nlambda_16 = 58.10\n'
        "lambda_22 = 17.97\nlambda_26 = -99.98\nlambda_66 = 609.35\nlambda_33 = 14.95\n"
        "lambda_34 = 4.49\nlambda_35 = 86.72\nlambda_44 = 123.47\nlambda_45 = 97.10\n"
        "lambda_55 = 944.44",
        'preset = "axisymmetric"\nlambda_11 = 60.0\nlambda_22 = 20.0\n'
        "lambda_26 = -100.0\nlambda_55 = 900.0",
    )
    a = axi.index("[aero]")
    b = axi.index("[atmosphere]")
    axi = (
        axi[:a]
        + (
            '[aero]\nmodel = "axisymmetric"\nS = 50.0\nr_D = [-6.5, 0.0, 0.0]\n'
            "C_T = [0.8, 0.0, -0.4]\nC_N = [0.5]\nC_m = [0.3]\n\n"
        )
        + axi[b:]
    )
    sysm = _load(axi)
    L = np.asarray(sysm.apparent_mass.matrix())
    assert L[1, 1] == L[2, 2] == 20.0 and L[2, 4] == 100.0
    assert "C_T[a2]" in sysm.parameter_names()


@pytest.mark.slow
def test_cli_stability_trim_simulate(tmp_path, capsys):
    assert main(["stability", FILE, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["stable"] is True
    np.testing.assert_allclose(out["trim"]["airspeed_m_s"], 11.0, rtol=1e-3)
    np.testing.assert_allclose(out["trim"]["sink_rate_m_s"], 4.5, rtol=1e-3)
    assert main(["trim", FILE]) == 0
    assert "glide_ratio" in capsys.readouterr().out
    assert (
        main(["simulate", FILE, "--t1", "20", "--out", str(tmp_path), "--no-plot"]) == 0
    )
    assert (tmp_path / "trajectory.csv").is_file()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["t_end_s"] == pytest.approx(20.0) and not summary["impacted"]
    head = (tmp_path / "trajectory.csv").read_text().splitlines()
    assert head[0].startswith("t,position_ned[0]") and len(head) == 1202
    # Errors go to stderr with exit code 2.
    bad = tmp_path / "bad.toml"
    bad.write_text(pathlib.Path(FILE).read_text().replace("mass = 6.0", "mass = -6.0"))
    assert main(["stability", str(bad)]) == 2
    assert "canopy.mass" in capsys.readouterr().err


def test_cli_bad_file_exit_code(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(pathlib.Path(FILE).read_text().replace("S = 30.0", "S = -30.0"))
    for cmd in ("stability", "trim", "simulate"):
        assert main([cmd, str(bad)]) == 2
        err = capsys.readouterr().err
        assert "bad.toml:" in err and "aero.S" in err and "-30.0" in err
