"""The command line's error paths: each exits with its code and a message naming the
problem (missing files, argparse errors, a verb a kind lacks, no trim, a failed
simulation, a bad --free name, a bad --map, --t1 <= 0)."""

import pathlib

import pytest

from kitejax.cli._main import main

ROOT = pathlib.Path(__file__).resolve().parents[2]
CANOPY = ROOT / "data/systems/canopy_payload.toml"
PLANAR = ROOT / "data/systems/planar_1964_si.toml"
DROP = ROOT / "data/virtual/canopy_drop_60s"


def _run(capsys, argv):
    """Exit code and stderr of one command (argparse exits through SystemExit)."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def _edited(tmp_path, old, new, name="edited.toml"):
    text = CANOPY.read_text()
    assert old in text, old
    path = tmp_path / name
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("verb", ["stability", "trim", "simulate"])
def test_missing_system_file(tmp_path, capsys, verb):
    code, err = _run(capsys, [verb, tmp_path / "none.toml"])
    assert code == 2
    assert "none.toml" in err and "cannot read file" in err


@pytest.mark.parametrize(
    "argv, match",
    [
        (["stability"], "the following arguments are required: file"),
        (["simulate", CANOPY, "--t1", "abc"],
         "argument --t1: invalid float value: 'abc'"),
        (["fly", CANOPY], "invalid choice: 'fly'"),
        (["fit", DROP], "the following arguments are required: --system"),
        (["fit", DROP, "--system", CANOPY, "--start", "guess"],
         "argument --start: invalid choice: 'guess'"),
        (["make-drop", CANOPY], "the following arguments are required: --out"),
    ],
)  # fmt: skip
def test_argparse_errors(capsys, argv, match):
    code, err = _run(capsys, argv)
    assert code == 2
    assert match in err and "usage: kitejax" in err


def test_verb_not_available_for_kind(capsys, monkeypatch):
    import kitejax.cli._planar as planar

    monkeypatch.delattr(planar, "trim")
    code, err = _run(capsys, ["trim", PLANAR])
    assert code == 2
    assert "kitejax trim: not available for system kind 'planar-parachute-load'" in err


def test_t1_not_positive(tmp_path, capsys):
    for t1 in ("0", "-1"):
        code, err = _run(capsys, ["simulate", PLANAR, "--t1", t1, "--out", tmp_path])
        assert code == 2 and f"--t1 must be a positive number, got {float(t1)}" in err
    code, err = _run(capsys, ["simulate", CANOPY, "--t1", "0", "--out", tmp_path])
    assert code == 2 and "--t1 must be > 0, got 0.0" in err
    assert not any(tmp_path.iterdir())  # nothing written


def test_failed_simulation(tmp_path, capsys):
    path = _edited(tmp_path, "[simulate]\n", "[simulate]\nmax_steps = 5\n")
    out = tmp_path / "out"
    code, err = _run(capsys, ["simulate", path, "--t1", "5", "--out", out, "--no-plot"])
    assert code == 2
    assert "edited.toml: the simulation failed" in err and "max_steps" in err
    assert not out.exists()  # no partial output


@pytest.mark.slow
def test_no_trim_found(tmp_path, capsys):
    # A guess flying backwards and sideways, far from the glide: the solve fails.
    path = _edited(
        tmp_path, "v_body = [4.5, 10.0, 0.0]\ndelta", "v_body = [-40.0, 0.0, 30.0]\ndelta"
    )
    for verb in ("trim", "stability"):
        code, err = _run(capsys, [verb, path])
        assert code == 2
        assert "edited.toml: no trim found from the [trim] guess" in err


def test_fit_bad_free_name(tmp_path, capsys):
    argv = ["fit", DROP, "--system", DROP / "system.toml", "--free", "lambda_11",
            "C_x[zz]", "--quiet", "--no-plot", "--out", tmp_path / "out"]  # fmt: skip
    code, err = _run(capsys, argv)
    assert code == 2
    assert "unknown free parameter 'C_x[zz]'" in err and "'C_x[a1]'" in err
    assert not (tmp_path / "out").exists()


def test_fit_bad_map_and_missing_log(tmp_path, capsys):
    base = ["--system", DROP / "system.toml", "--free", "lambda_11", "--quiet",
            "--out", tmp_path / "out"]  # fmt: skip
    code, err = _run(capsys, ["fit", DROP, "--map", tmp_path / "nomap.toml", *base])
    assert code == 2 and "nomap.toml: cannot read file" in err
    bad = tmp_path / "badmap.toml"
    bad.write_text("[channels.x]\nkind = 'blob'\n")
    code, err = _run(capsys, ["fit", DROP, "--map", bad, *base])
    assert code == 2 and "badmap.toml: missing required key 'time'" in err
    code, err = _run(capsys, ["fit", tmp_path / "nolog.csv", *base])
    assert code == 2 and "flight log" in err and "nolog.csv' not found" in err
    assert not (tmp_path / "out").exists()
