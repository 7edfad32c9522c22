"""`kitejax params`, `kitejax --version` and the examples and exit codes in every
verb's `--help`."""

import argparse
import json
import os
import pathlib
import shlex
import subprocess
import sys
import tomllib

import pytest

from kitejax._toml import load_toml
from kitejax.cli._main import EXAMPLES, _build_parser, main
from kitejax.config._system_file import load_system

ROOT = pathlib.Path(__file__).resolve().parents[2]
AXISYM = ROOT / "data/systems/axisym_canopy_48kg.toml"
SEED = ROOT / "data/systems/planar_1964.toml"


def _run(capsys, argv):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


# ------------------------------------------------------------------ params
def test_params_lists_every_name_with_value_and_unit(capsys):
    code, out, err = _run(capsys, ["params", AXISYM])
    assert code == 0, err
    system = load_system(load_toml(str(AXISYM)))
    lines = out.splitlines()
    for name in system.parameter_refs():
        assert any(line.split()[:1] == [name] for line in lines), name
    row = next(line for line in lines if line.split()[:1] == ["lambda_55"])
    assert row.split()[1:4] == ["650", "kg", "m^2"]  # value, unit "kg m^2"
    assert "canopy: apparent mass" in lines
    lam33 = next(line for line in lines if line.split()[:1] == ["lambda_33"])
    assert "tied: = lambda_22" in lam33
    assert "y0.attitude[0]" in out and "<channel>.bias[i]" in out


def test_params_json_matches_the_file(capsys):
    code, out, _ = _run(capsys, ["params", SEED, "--json"])
    assert code == 0
    data = json.loads(out)
    with open(SEED, "rb") as f:
        raw = tomllib.load(f)["parameters"]
    assert data["kind"] == "planar-parachute-load"
    values = {p["name"]: p["value"] for p in data["parameters"]}
    assert set(values) == set(raw) - {"r", "rho", "g"}
    for name, v in values.items():
        assert v == pytest.approx(float(raw[name]), rel=1e-12), name
    assert all(p["unit"] == "1" for p in data["parameters"])  # dimensionless form
    assert [s["name"] for s in data["initial_state"]] == [
        "y0.v_x", "y0.v_y", "y0.omega", "y0.theta"
    ]  # fmt: skip


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda d: ROOT / "data/systems/telemega_prometheus.map.toml",
         "telemega_prometheus.map.toml: missing table [system]"),
        (lambda d: d / "none.toml", "none.toml: cannot read file"),
        (lambda d: (d / "bad.toml").write_text("[system\n") and d / "bad.toml",
         "bad.toml"),
    ],
)  # fmt: skip
def test_params_bad_input_is_one_line_and_exit_2(tmp_path, capsys, make, match):
    code, out, err = _run(capsys, ["params", make(tmp_path)])
    assert code == 2
    assert err.count("\n") == 1 and match in err and "Traceback" not in err


# ------------------------------------------------------------------ --version
def test_version_is_the_package_version_and_loads_no_jax():
    with open(ROOT / "pyproject.toml", "rb") as f:
        version = tomllib.load(f)["project"]["version"]
    code = (
        "import sys\n"
        "from kitejax.cli import main\n"
        "try:\n    main(['--version'])\nexcept SystemExit as e:\n    rc = e.code\n"
        "print('jax loaded' if 'jax' in sys.modules else 'no jax', rc)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True,
                          text=True, env=env, timeout=120, cwd=ROOT)  # fmt: skip
    lines = proc.stdout.splitlines()
    assert lines[0] == f"kitejax {version}", proc.stdout + proc.stderr
    assert lines[1].startswith("jax ") and "diffrax " in lines[1]
    assert lines[2] == "no jax 0"
    import kitejax

    assert kitejax.__version__ == version


def test_the_package_names_load_on_first_use():
    import kitejax

    assert kitejax.simulate.__module__ == "kitejax.analysis._simulate"
    assert "fit" in kitejax.__all__ and "fit" in dir(kitejax)
    assert len(kitejax.__all__) > 200
    for name in kitejax.__all__:  # every name of the import block resolves
        assert getattr(kitejax, name) is not None, name
    assert kitejax.physics.KiteAero is kitejax.KiteAero
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        kitejax.no_such_name  # noqa: B018


# ------------------------------------------------------------------ --help
def _verbs() -> dict[str, argparse.ArgumentParser]:
    parser = _build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_every_verb_has_examples_and_its_exit_codes():
    verbs = _verbs()
    assert set(verbs) == set(EXAMPLES) | {"params"}
    top = _build_parser().format_help()
    assert "kitejax --version" in top and "\n  3    (fit)" in top
    for name, sp in verbs.items():
        help_text = sp.format_help()
        assert "examples:\n  kitejax " + name in help_text, name
        codes = help_text.split("exit codes:")[1]
        for c in ("0 ", "2 ", "130 "):
            assert f"\n  {c}" in codes, (name, c)
        assert ("\n  3 " in codes) == (name == "fit"), name


def _examples() -> list[str]:
    """Every example of every --help, the program's own included."""
    out = []
    for sp in [_build_parser(), *_verbs().values()]:
        block = sp.epilog.split("examples:\n")[1].split("\n\n")[0]
        out += [line.strip() for line in block.splitlines()]
    return out


@pytest.mark.parametrize("example", _examples())
def test_every_example_parses_and_names_bundled_files(example, capsys):
    argv = shlex.split(example)
    assert argv[0] == "kitejax"
    try:
        _build_parser().parse_args(argv[1:])  # argparse exits 2 on a bad option
    except SystemExit as e:  # --help, --version: printed, exit 0
        assert e.code == 0, capsys.readouterr().err
    for token in argv[1:]:
        if token.startswith("data/"):
            assert (ROOT / token).exists(), token


@pytest.mark.parametrize(
    "example",
    [e for e in _examples() if e.split()[1] in ("params", "--version")]
    + ["kitejax stability data/systems/planar_1964.toml"],
)
def test_cheap_examples_run(example, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    code, out, err = _run(capsys, shlex.split(example)[1:])
    assert code == 0, err
    assert out.strip()


def test_the_generated_cli_page_shows_every_example():
    import importlib.util

    spec = importlib.util.spec_from_file_location("gen_cli", ROOT / "docs/gen_cli.py")
    gen_cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen_cli)
    page = gen_cli.cli_reference()
    for example in _examples():
        assert example in page, example
    assert "### `kitejax params`" in page and "### `kitejax report`" in page
