"""The practitioner's CLI (kitejax.cli._practice, _validation, _cache): the persistent
compilation cache (subprocesses), joint fits of several LOGs with a held-out span,
`predict` from fit.json, `map-template`, and bad input with exit codes and messages."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from kitejax.cli._cache import cache_dir
from kitejax.cli._main import main

ROOT = pathlib.Path(__file__).resolve().parents[2]
PLANAR = ROOT / "data" / "virtual" / "planar_1964"
SEED = ROOT / "data" / "systems" / "planar_1964.toml"


def _run(args, env):
    full = dict(os.environ, PYTHONPATH=str(ROOT), **env)
    return subprocess.run(
        [sys.executable, "-m", "kitejax.cli", *args],
        capture_output=True,
        text=True,
        env=full,
        cwd=ROOT,
        timeout=600,
    )


def test_cache_dir_resolution(monkeypatch, tmp_path):
    monkeypatch.delenv("KITEJAX_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == str(tmp_path / "xdg" / "kitejax" / "jax")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == str(tmp_path / "home" / ".cache" / "kitejax" / "jax")
    monkeypatch.setenv("KITEJAX_CACHE_DIR", str(tmp_path / "env"))
    assert cache_dir() == str(tmp_path / "env")
    assert cache_dir(str(tmp_path / "flag")) == str(tmp_path / "flag")


def test_cache_is_populated_and_no_cache_leaves_it_empty(tmp_path):
    args = ["simulate", str(SEED), "--no-plot", "--t1", "1.0"]
    on = tmp_path / "on"
    r = _run([*args, "--out", str(tmp_path / "o1")], {"KITEJAX_CACHE_DIR": str(on)})
    assert r.returncode == 0, r.stderr
    entries = [p.name for p in on.iterdir()]
    assert any(n.startswith("jit__simulate_jit") for n in entries), entries
    off = tmp_path / "off"
    r = _run(
        [*args, "--out", str(tmp_path / "o2"), "--no-cache"],
        {"KITEJAX_CACHE_DIR": str(off)},
    )
    assert r.returncode == 0, r.stderr
    assert not off.exists() or not any(off.iterdir())


def _second_record(tmp_path):
    """The planar record with its noise re-drawn (a second drop of the same system)."""
    rec = tmp_path / "second"
    shutil.copytree(PLANAR, rec)
    lines = (PLANAR / "log.csv").read_text().splitlines()
    rng = np.random.default_rng(7)
    head, out = lines[0], [lines[0]]
    names = head.split(",")
    truth = json.loads((PLANAR / "truth.json").read_text())
    sig = {s: v["sigma"] for s, v in truth["sensors"].items()}
    for line in lines[1:]:
        cells = line.split(",")
        for j, name in enumerate(names[1:], start=1):
            if cells[j] != "nan":
                s = sig.get(name, [0.0])[0]
                cells[j] = f"{float(cells[j]) + 0.5 * s * rng.standard_normal():.9g}"
        out.append(",".join(cells))
    (rec / "log.csv").write_text("\n".join(out) + "\n")
    return rec


def _planar_system(tmp_path, table):
    sysfile = tmp_path / "system.toml"
    sysfile.write_text((PLANAR / "system.toml").read_text() + "\n" + table)
    return str(sysfile)


@pytest.mark.slow
def test_joint_fit_with_held_out_span_and_predict(tmp_path, capsys):
    second = _second_record(tmp_path)
    sysfile = _planar_system(
        tmp_path,
        '[fit]\nfree = ["C_T", "omega.bias[0]"]\nt1 = 0.6\nmax_steps = 30\n'
        '[fit.bounds]\n"C_T" = [0.5, 2.0]\n',
    )
    out = tmp_path / "fit"
    code = main(
        ["fit", str(PLANAR), str(second), "--system", sysfile, "--out", str(out)]
        + ["--quiet", "--validate", "0.2", "0.3", "--no-plot"]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    d = json.loads((out / "fit.json").read_text())
    names = [p["name"] for p in d["parameters"]]
    # shared system parameter, per-record sensor calibration
    assert names == ["C_T", "omega.bias[0]#0", "omega.bias[0]#1"]
    assert len(d["records"]) == 2 and len(d["fitted"]["records"]) == 2
    # Both records' truth.json (beside each LOG) give the recovery table.
    rec = {r["name"]: r for r in json.loads((out / "recovery.json").read_text())}
    assert set(rec) == set(names)
    assert all(abs(r["z"]) < 4 for r in rec.values()), rec
    assert "recovery against the truth" in captured.out
    for k in (0, 1):
        v = json.loads((out / f"validation_record{k}.json").read_text())
        assert v["span"][0] >= 0.2 and v["span"][1] <= 0.3 and v["success"]
        om = [c for c in v["channels"] if c["channel"] == "omega"][0]
        assert om["r2"] > 0.9, om  # the swing is predicted beyond the fitted span
    assert "validation on [0.2, 0.3] s" in captured.out
    # predict rebuilds the fit from fit.json: on the held-out span it reproduces
    # what the fit's own FitResult predicted there (validation_record0.json).
    pout = tmp_path / "pred"
    code = main(
        ["predict", str(PLANAR), "--system", sysfile, "--fit", str(out / "fit.json")]
        + ["--span", "0.2", "0.3", "--out", str(pout), "--no-plot"]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "initial state: fit" in captured.out
    p = json.loads((pout / "validation.json").read_text())
    v0 = json.loads((out / "validation_record0.json").read_text())
    fitted = {(c["channel"], c["component"]): c for c in v0["channels"]}
    for c in p["channels"]:
        f = fitted[(c["channel"], c["component"])]
        assert c["n"] == f["n"], (c, f)
        assert c["rms"] == pytest.approx(f["rms"], rel=1e-6), (c, f)
    # The second record's own initial state and calibration: record 1.
    code = main(
        ["predict", str(second), "--system", sysfile, "--fit", str(out / "fit.json")]
        + ["--record", "1", "--out", str(tmp_path / "pred1"), "--no-plot"]
    )
    assert code == 0 and "initial state: fit" in capsys.readouterr().out


def test_fit_and_predict_bad_input(tmp_path, capsys):
    sysfile = _planar_system(tmp_path, '[fit]\nfree = ["C_T"]\n')
    cases = [
        (["fit", str(tmp_path / "nope.csv"), "--system", sysfile], "not found"),
        (["fit", str(PLANAR), "--system", sysfile, "--validate", "1", "1"], "T0 < T1"),
        (["fit", str(PLANAR), "--system", sysfile, "--validate", "5", "9"], "outside"),
        (
            ["fit", str(PLANAR), str(PLANAR), "--system", sysfile]
            + ["--validate", "-1", "9"],
            "nothing left to fit",
        ),
        (
            ["fit", str(PLANAR), "--system", sysfile, "--truth", "a.json", "b.json"],
            "one truth.json per LOG (1), got 2",
        ),
        (
            ["fit", str(PLANAR), "--system", sysfile, "--truth", str(tmp_path / "t")],
            "not found",
        ),
        (
            ["predict", str(PLANAR), "--system", sysfile, "--fit", str(tmp_path / "f")],
            "--fit: ",
        ),
    ]
    (tmp_path / "old.json").write_text('{"parameters": []}')
    cases.append(
        (
            ["predict", str(PLANAR), "--system", sysfile]
            + ["--fit", str(tmp_path / "old.json")],
            "no 'fitted' block",
        )
    )
    (tmp_path / "broken.json").write_text("{")
    cases.append(
        (
            ["predict", str(PLANAR), "--system", sysfile]
            + ["--fit", str(tmp_path / "broken.json")],
            "not valid JSON",
        )
    )
    for args, msg in cases:
        code = main([*args, "--no-cache", "--out", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert code == 2, (args, err)
        assert msg in err and err.startswith("kitejax: error:"), (msg, err)
    assert not (tmp_path / "o").exists()


def test_map_template_cli(tmp_path, capsys):
    csv = tmp_path / "logger.csv"
    rows = [
        f"{i * 10},{0.01 * i},{-0.02 * i},{0.005 * i},{100000 - i}" for i in range(50)
    ]
    csv.write_text("time_ms,gyro_x_rads,gyro_y_rads,gyro_z_rads,baro_pa\n")
    csv.write_text(csv.read_text() + "\n".join(rows) + "\n")
    assert main(["map-template", str(csv)]) == 0
    out = capsys.readouterr().out
    assert "comes from the column names: it loads as written" in out
    written = tmp_path / "logger.map.toml"
    from kitejax.logs._channel_map import load_log

    log = load_log(str(csv), str(written))
    np.testing.assert_allclose(log["gyro"].t[:3], [0.0, 0.01, 0.02])
    before = written.read_text()
    assert main(["map-template", str(csv)]) == 2
    err = capsys.readouterr().err
    assert "exists; give --force" in err and written.read_text() == before
    assert main(["map-template", str(csv), "--force", "--out", str(written)]) == 0
    assert main(["map-template", str(tmp_path / "missing.csv")]) == 2
    assert "not found" in capsys.readouterr().err


def test_in_process_main_restores_error_mode(tmp_path, capsys):
    """The cache switches equinox's checks to NaN for the command only: an in-process
    caller (these tests) gets raising checks back for what it traces afterwards."""
    import equinox as eqx
    import equinox._errors as errors
    import jax
    import jax.numpy as jnp

    before = (errors.EQX_ON_ERROR, os.environ.get("EQX_ON_ERROR"))
    csv = tmp_path / "a.csv"
    csv.write_text("time,baro_m\n0,1\n1,2\n")
    assert main(["map-template", str(csv), "--cache-dir", str(tmp_path / "c")]) == 0
    capsys.readouterr()
    assert (errors.EQX_ON_ERROR, os.environ.get("EQX_ON_ERROR")) == before
    f = jax.jit(lambda x: eqx.error_if(x, x > 0, "positive"))
    with pytest.raises(Exception, match="positive"):
        jax.block_until_ready(f(jnp.asarray(1.0)))
