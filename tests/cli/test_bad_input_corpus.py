"""The bad-input corpus of the command line: outputs, control and the fit's inputs.

`CASES` is a table of cases, each `(name, make, exit, fragment)`: `make(tmp_path)`
writes the input (a bundled `data/` example with one thing broken) and returns the
command line, `exit` is the expected exit code and `fragment` a piece of the expected
message. Every case runs through `kitejax.cli.main` in-process; a bad input must give
its exit code, one line on stderr (argparse: its usage and one error line), no
traceback and no output folder. The cases fail before anything is compiled.

After the table: behaviour that needs a real run (a make-drop with `--force`, the
umask, a write failure after a fit, Ctrl-C during the iterations and during the
compilation, in subprocesses), the latency-aware fit window and the initial-state
note.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from kitejax.cli._main import main, warnings_once

ROOT = pathlib.Path(__file__).resolve().parents[2]
DROP = ROOT / "data" / "virtual" / "canopy_drop_60s"
SYS = DROP / "system.toml"
AXISYM = ROOT / "data" / "virtual" / "axisym_drop"
PLANAR = ROOT / "data" / "virtual" / "planar_1964"
SEED_DIM = ROOT / "data" / "systems" / "planar_1964_si.toml"
PLANAR_SENSORS = ROOT / "data" / "virtual" / "sources" / "planar_sensors.toml"
CANOPY = ROOT / "data" / "systems" / "canopy_payload.toml"
MC = ROOT / "data" / "systems" / "canopy_payload_mc.toml"


# -- helpers that write broken inputs ------------------------------------------------
def _edited(tmp, src, old, new, name="edited.toml"):
    """`src` with its first `old` replaced by `new`, written to `tmp/name`."""
    text = pathlib.Path(src).read_text()
    assert old in text, old
    path = tmp / name
    path.write_text(text.replace(old, new, 1))
    return path


def _fit_table(tmp, lines: str, name="fit.toml"):
    """The canopy drop's system file with a `[fit]` table."""
    return _edited(tmp, SYS, "[system]\n", f"[fit]\n{lines}\n[system]\n", name)


def _fit(tmp, *extra, system=SYS, log=DROP):
    return ["fit", log, "--system", system, "--free", "lambda_11", "--quiet",
            "--no-plot", "--out", tmp / "out", *extra]  # fmt: skip


def _drop_copy(tmp, csv_text=None, map_text=None):
    d = tmp / "drop"
    d.mkdir()
    (d / "log.csv").write_text((DROP / "log.csv").read_text() if csv_text is None
                               else csv_text)  # fmt: skip
    (d / "map.toml").write_text((DROP / "map.toml").read_text() if map_text is None
                                else map_text)  # fmt: skip
    return d


def _read_only_folder(tmp):
    """A folder nothing can be created in (also for root: the immutable flag), or
    None where neither works."""
    d = tmp / "ro"
    d.mkdir()
    os.chmod(d, 0o555)
    if os.geteuid() == 0:
        subprocess.run(["chattr", "+i", str(d)], capture_output=True)
    try:
        (d / "probe").write_text("x")
    except OSError:
        return d
    (d / "probe").unlink()
    return None


def _users_file(tmp, name="fit.json", text='{"mine": true}\n'):
    out = tmp / "out"
    out.mkdir(exist_ok=True)
    (out / name).write_text(text)
    return out


def _kitejax_wrote(folder, name, text):
    """A file kitejax wrote in `folder` (through its atomic writer, so it is in the
    folder's manifest)."""
    from kitejax._atomic import atomic_write_text, guard_outputs

    with guard_outputs():
        atomic_write_text(folder / name, text)


# -- the table ------------------------------------------------------------------------
def c_missing_log(t):
    return _fit(t, log=t / "nolog.csv")


def c_log_folder_without_csv(t):
    (t / "empty").mkdir()
    return _fit(t, log=t / "empty")


def c_missing_system(t):
    return _fit(t, system=t / "nosys.toml")


def c_system_is_folder(t):
    (t / "sysdir").mkdir()
    return _fit(t, system=t / "sysdir")


def c_bad_toml(t):
    return _fit(t, system=_edited(t, SYS, "[system]", "[system"))


def c_not_utf8(t):
    p = t / "binary.toml"
    p.write_bytes(b"[system]\nkind = \xff\xfe\n")
    return _fit(t, system=p)


def c_unknown_fit_key(t):
    return _fit(t, system=_fit_table(t, "maxsteps = 10"))


def c_wrong_type(t):
    return _fit(t, system=_fit_table(t, 'max_steps = "ten"'))


def c_non_physical_mass(t):
    return _fit(t, system=_edited(t, SYS, "mass = 6.0", "mass = -6.0"))


def c_method_choice(t):
    return _fit(t, system=_fit_table(t, 'method = "newton"'))


def c_y0_length(t):
    return _fit(t, system=_fit_table(t, "y0 = [1.0, 2.0]"))


def c_bound_not_free(t):
    return _fit(t, system=_fit_table(t, '[fit.bounds]\n"lambda_22" = [0.0, 5.0]'))


def c_unknown_free_name(t):
    return _fit(t, "--free", "lambda_11", "C_x[zz]")


def c_tie_term_free(t):
    return ["fit", AXISYM, "--system", AXISYM / "system.toml", "--free", "lambda_26",
            "lambda_35", "--tie", "lambda_26=-lambda_35", "--quiet", "--out",
            t / "out"]  # fmt: skip


def c_untie_unknown(t):
    return ["fit", AXISYM, "--system", AXISYM / "system.toml", "--free", "lambda_22",
            "--untie", "lambda_99", "--quiet", "--out", t / "out"]  # fmt: skip


def c_channels_missing(t):
    return _fit(t, system=_fit_table(t, 'channels = ["gps", "gyro"]'))


def c_channel_empty_in_window(t):
    return _fit(t, "--t0", "0.01", "--t1", "0.04",
                system=_fit_table(t, 'channels = ["gyro", "baro"]'))  # fmt: skip


def c_t0_after_log(t):
    return _fit(t, "--t0", "500")


def c_t1_before_t0(t):
    return _fit(t, "--t0", "5", "--t1", "2")


def c_fit_table_t1_before_t0(t):
    return _fit(t, system=_fit_table(t, "t0 = 30.0\nt1 = 10.0"))


def c_t1_not_finite(t):
    return _fit(t, "--t1", "nan")


def c_t0_not_a_number(t):
    return _fit(t, "--t0", "five")


def c_unknown_option(t):
    return _fit(t, "--frre", "lambda_11")


def c_unknown_verb(t):
    return ["identify", SYS]


def c_out_is_file(t):
    (t / "afile").write_text("x")
    return [*_fit(t)[:-1], t / "afile"]


def c_out_parent_is_file(t):
    (t / "afile").write_text("x")
    return [*_fit(t)[:-1], t / "afile" / "sub"]


def c_out_read_only(t):
    ro = _read_only_folder(t)
    if ro is None:
        pytest.skip("cannot make a folder read-only here")
    return [*_fit(t)[:-1], ro / "out"]


def c_out_holds_users_fit_json(t):
    _users_file(t)
    return _fit(t)


def c_out_users_file_changed_since(t):
    out = t / "out"
    out.mkdir()
    _kitejax_wrote(out, "fit.json", '{"written": "by kitejax"}\n')
    (out / "fit.json").write_text('{"edited": "by the user"}\n')
    return _fit(t)


def c_out_kitejax_file_replaceable(t):
    # kitejax's own unchanged fit.json passes the check: the next error is the free name
    out = t / "out"
    out.mkdir()
    _kitejax_wrote(out, "fit.json", '{"written": "by kitejax"}\n')
    return _fit(t, "--free", "C_x[zz]")


def c_force_passes_the_check(t):
    _users_file(t)
    return _fit(t, "--force", "--free", "C_x[zz]")


def c_profile_not_free(t):
    return _fit(t, "--profile", "lambda_22")


def c_map_missing(t):
    return _fit(t, "--map", t / "nomap.toml")


def c_map_is_folder(t):
    (t / "mapdir").mkdir()
    return _fit(t, "--map", t / "mapdir")


def c_map_bad_kind(t):
    text = (
        (DROP / "map.toml").read_text().replace('kind = "angular_rate"', 'kind = "gyr"')
    )
    return _fit(t, log=_drop_copy(t, map_text=text))


def c_empty_csv(t):
    return _fit(t, log=_drop_copy(t, csv_text=""))


def c_predict_fit_missing(t):
    return ["predict", DROP, "--system", SYS, "--fit", t / "nofit.json", "--out",
            t / "out"]  # fmt: skip


def c_predict_fit_not_json(t):
    (t / "fit.json").write_text("{")
    return ["predict", DROP, "--system", SYS, "--fit", t / "fit.json", "--out",
            t / "out"]  # fmt: skip


def c_make_drop_over_users_files(t):
    out = _users_file(t, "log.csv", "time,x\n0,1\n")
    (out / "README.md").write_text("my notes\n")
    return ["make-drop", CANOPY, "--out", out, "--t1", "1"]


def c_make_drop_seed(t):
    return ["make-drop", CANOPY, "--out", t / "out", "--seed", "-1"]


def c_make_drop_sensors_missing(t):
    return ["make-drop", CANOPY, "--out", t / "out", "--sensors", t / "s.toml"]


def c_make_drop_t1(t):
    return ["make-drop", CANOPY, "--out", t / "out", "--t1", "-1"]


def c_simulate_unknown_kind(t):
    p = _edited(t, SYS, 'kind = "canopy-payload"', 'kind = "blimp"')
    return ["simulate", p, "--out", t / "out"]


def c_simulate_over_users_trajectory(t):
    _users_file(t, "trajectory.csv", "t,x\n")
    return ["simulate", CANOPY, "--out", t / "out", "--t1", "1", "--no-plot"]


def c_montecarlo_samples(t):
    return ["montecarlo", MC, "--samples", "0", "--out", t / "out"]


def c_montecarlo_out_is_file(t):
    (t / "afile").write_text("x")
    return ["montecarlo", MC, "--out", t / "afile"]


def c_sensitivity_no_table(t):
    return ["sensitivity", SYS, "--out", t / "out"]


CASES = [
    ("missing log", c_missing_log, 2, "nolog.csv' not found"),
    ("log folder without log.csv", c_log_folder_without_csv, 2,
     "is a folder without a log.csv"),
    ("missing system file", c_missing_system, 2, "nosys.toml: cannot read file"),
    ("system file is a folder", c_system_is_folder, 2,
     "sysdir: cannot read file: Is a directory"),
    ("bad TOML", c_bad_toml, 2, "edited.toml: invalid TOML"),
    ("system file not UTF-8", c_not_utf8, 2, "binary.toml: not a UTF-8 text file"),
    ("unknown [fit] key", c_unknown_fit_key, 2, "unknown key 'maxsteps'"),
    ("wrong type", c_wrong_type, 2, "'fit.max_steps': expected an integer"),
    ("non-physical mass", c_non_physical_mass, 2,
     "key 'canopy.mass': must be > 0, got -6.0"),
    ("unknown method", c_method_choice, 2, "must be one of ['adam', 'gn', 'lm']"),
    ("y0 of the wrong length", c_y0_length, 2, "'fit.y0': expected 13 numbers"),
    ("bound on a fixed parameter", c_bound_not_free, 2,
     "name parameters that are not free: ['lambda_22']"),
    ("unknown free name", c_unknown_free_name, 2, "unknown free parameter 'C_x[zz]'"),
    ("free name fixed by a --tie", c_tie_term_free, 2,
     "fixes lambda_35 to follow lambda_26, but it is also free"),
    ("--untie of no tie", c_untie_unknown, 2, "--untie 'lambda_99': unknown tie"),
    ("[fit] channels the map lacks", c_channels_missing, 2,
     "[fit] channels names ['gps'], which the log"),
    ("[fit] channel empty in the window", c_channel_empty_in_window, 2,
     "channels ['baro'] of"),
    ("--t0 after the log", c_t0_after_log, 2,
     "the fit window [500, inf] s holds no samples"),
    ("--t1 before --t0", c_t1_before_t0, 2, "needs t1 > t0, got t0 = 5, t1 = 2"),
    ("[fit] t1 before t0", c_fit_table_t1_before_t0, 2, "t1 must be > t0"),
    ("--t1 not finite", c_t1_not_finite, 2, "--t1 must be a finite time"),
    ("--t0 not a number", c_t0_not_a_number, 2,
     "argument --t0: invalid float value: 'five'"),
    ("unknown option", c_unknown_option, 2, "unrecognized arguments: --frre"),
    ("unknown verb", c_unknown_verb, 2, "invalid choice: 'identify'"),
    ("--out is a file", c_out_is_file, 2, "is a file: --out names a folder"),
    ("--out below a file", c_out_parent_is_file, 2, "is a file, not a folder"),
    ("--out read-only", c_out_read_only, 2, "is not writable"),
    ("--out holds the user's fit.json", c_out_holds_users_fit_json, 2,
     "holds fit.json, which kitejax did not write"),
    ("--out file changed since kitejax wrote it", c_out_users_file_changed_since, 2,
     "holds fit.json, which kitejax did not write (not in its "
     ".kitejax-manifest.json, or changed since)"),
    ("--out file kitejax wrote is replaceable", c_out_kitejax_file_replaceable, 2,
     "unknown free parameter 'C_x[zz]'"),
    ("--force passes the check", c_force_passes_the_check, 2,
     "unknown free parameter 'C_x[zz]'"),
    ("--profile of a fixed name", c_profile_not_free, 2,
     "--profile lambda_22: not free in this fit"),
    ("missing --map", c_map_missing, 2, "nomap.toml: cannot read file"),
    ("--map is a folder", c_map_is_folder, 2, "mapdir: cannot read file"),
    ("unknown channel kind", c_map_bad_kind, 2, "'gyr'"),
    ("empty CSV", c_empty_csv, 2, "log.csv: no header or no data rows"),
    ("predict: missing --fit", c_predict_fit_missing, 2, "--fit: "),
    ("predict: --fit not JSON", c_predict_fit_not_json, 2, "not valid JSON"),
    ("make-drop over the user's log.csv and README.md", c_make_drop_over_users_files,
     2, "holds README.md, log.csv, which kitejax did not write"),
    ("make-drop negative seed", c_make_drop_seed, 2, "--seed must be >= 0, got -1"),
    ("make-drop missing sensors", c_make_drop_sensors_missing, 2,
     "s.toml: cannot read file"),
    ("make-drop --t1 before the start", c_make_drop_t1, 2,
     "--t1 must be a time after the start t0 = 0 s"),
    ("unknown system kind", c_simulate_unknown_kind, 2, "got 'blimp'"),
    ("simulate over the user's trajectory.csv", c_simulate_over_users_trajectory, 2,
     "holds trajectory.csv, which kitejax did not write"),
    ("montecarlo --samples 0", c_montecarlo_samples, 2,
     "--samples must be a positive integer, got 0"),
    ("montecarlo --out is a file", c_montecarlo_out_is_file, 2,
     "is a file: --out names a folder"),
    ("sensitivity without [sensitivity]", c_sensitivity_no_table, 2,
     "no [sensitivity] table"),
]  # fmt: skip


def _run(capsys, argv):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        code = e.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.parametrize(
    "make, exit_code, fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_input(tmp_path, capsys, make, exit_code, fragment):
    argv = [str(a) for a in make(tmp_path)]
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    out_given = "--out" in argv and not os.path.exists(argv[argv.index("--out") + 1])
    code, _, err = _run(capsys, argv)
    assert code == exit_code, err
    assert fragment in err, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if lines and lines[0].startswith("usage: kitejax"):  # argparse: usage + one error
        assert lines[-1].startswith("kitejax") and ": error: " in lines[-1], err
    else:
        assert len(lines) == 1 and lines[0].startswith("kitejax: error: "), err
    # nothing of the user's changed, no output folder made
    assert {p: p.read_bytes() for p in before} == before
    if out_given:
        assert not os.path.exists(argv[argv.index("--out") + 1])


def test_the_corpus_is_large_enough():
    assert len(CASES) >= 40 and len({c[0] for c in CASES}) == len(CASES)


# -- warnings ---------------------------------------------------------------------------
def test_warnings_are_one_line_each_once_without_source_paths(capsys):
    with warnings.catch_warnings(), warnings_once():
        warnings.simplefilter("default")  # as in a plain Python process
        warnings.warn("the initial position is\n  209 m from the log", stacklevel=1)
        warnings.warn("the initial position is 209 m from the log", stacklevel=1)
        warnings.warn("another", RuntimeWarning, stacklevel=1)
    err = capsys.readouterr().err
    assert (
        err == "warning: the initial position is 209 m from the log\nwarning: another\n"
    )


# -- real runs --------------------------------------------------------------------------
def _planar_drop(tmp, out, *extra):
    return main(["make-drop", str(SEED_DIM), "--out", str(out), "--t1", "0.05",
                 "--sensors", str(PLANAR_SENSORS), "--no-cache", *extra])  # fmt: skip


def test_make_drop_force_manifest_and_umask(tmp_path, capsys):
    """make-drop refuses the user's files, replaces them with --force, lists what it
    wrote in the manifest (so a rerun needs no --force), and its files follow the
    umask (0644 under 022, 0640 under 027; mkstemp alone gives 0600)."""
    out = tmp_path / "drop"
    out.mkdir()
    (out / "log.csv").write_text("my own log\n")
    (out / "README.md").write_text("my notes\n")
    assert _planar_drop(tmp_path, out) == 2
    assert "holds README.md, log.csv, which kitejax did not write" in (
        capsys.readouterr().err
    )
    assert (out / "log.csv").read_text() == "my own log\n"
    old = os.umask(0o022)
    try:
        assert _planar_drop(tmp_path, out, "--force") == 0, capsys.readouterr().err
        modes = {p.name: p.stat().st_mode & 0o777 for p in out.iterdir()}
        os.umask(0o027)
        assert _planar_drop(tmp_path, out) == 0, capsys.readouterr().err  # no --force
        modes27 = {p.name: p.stat().st_mode & 0o777 for p in out.iterdir()}
    finally:
        os.umask(old)
    names = {"log.csv", "map.toml", "truth.json", "system.toml", "README.md"}
    assert set(modes) == names | {".kitejax-manifest.json"}
    assert set(modes.values()) == {0o644}, modes
    assert set(modes27.values()) == {0o640}, modes27
    assert (out / "log.csv").read_text().startswith("time,")
    manifest = json.loads((out / ".kitejax-manifest.json").read_text())
    assert set(manifest["files"]) == names
    import hashlib

    digest = hashlib.sha256((out / "log.csv").read_bytes()).hexdigest()
    assert manifest["files"]["log.csv"]["sha256"] == digest
    (out / "map.toml").write_text((out / "map.toml").read_text() + "# my edit\n")
    assert _planar_drop(tmp_path, out) == 2  # the user edited it: theirs now
    assert "holds map.toml, which kitejax did not write" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny_fit_system(tmp_path_factory):
    """The planar drop's system file with a small [fit] table (0.6 s, two names)."""
    d = tmp_path_factory.mktemp("tiny")
    p = d / "system.toml"
    p.write_text((PLANAR / "system.toml").read_text() + '\n[fit]\nfree = ["C_T", '
                 '"omega.bias[0]"]\nt1 = 0.6\nmax_steps = 30\n')  # fmt: skip
    return p


def test_write_failure_after_a_fit_prints_the_result_first(
    tmp_path, capsys, monkeypatch, tiny_fit_system
):
    """A disk that fills up while the report is written: the parameter table is on
    stdout already, the error is one line and the exit code 2."""
    import kitejax._atomic as atomic

    real = os.replace

    def full_disk(src, dst):
        if os.path.basename(dst) == "fit.json":
            raise OSError(28, "No space left on device", str(dst))
        return real(src, dst)

    monkeypatch.setattr(atomic.os, "replace", full_disk)
    out = tmp_path / "out"
    code, stdout, err = _run(capsys, ["fit", PLANAR, "--system", tiny_fit_system,
                                      "--out", out, "--quiet", "--no-plot"])  # fmt: skip
    assert code == 2, err
    assert "C_T" in stdout and "status: converged" in stdout
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == [f"kitejax: error: {out / 'fit.json'}: No space left on device"]
    assert not (out / "fit.json").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".tmp-")]


def _spawn(args, ignore_sigint=False):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "kitejax.cli", *map(str, args)]
    if ignore_sigint:  # as a background job of a non-interactive shell
        cmd = ["/bin/sh", "-c", 'trap "" INT; exec "$0" "$@"', *cmd]
    return subprocess.Popen(  # (no preexec_fn: a fork of this JAX process warns)
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        cwd=ROOT,
    )  # fmt: skip


def _interrupt_after(proc, marker: str, timeout=400.0):
    """SIGINT once `marker` appears on stderr; (seconds until exit, stderr)."""
    lines = []
    t_end = time.monotonic() + timeout
    for line in proc.stderr:
        lines.append(line)
        if marker in line or time.monotonic() > t_end:
            break
    assert any(marker in ln for ln in lines), "".join(lines)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, rest = proc.communicate(timeout=120)
    return time.monotonic() - t0, "".join(lines) + rest


def test_ctrl_c_during_the_iterations_keeps_the_best_iterate(tmp_path):
    """Ctrl-C after the first iteration: exit 130 within a few seconds, one line, and
    the best iterate so far in the file it names."""
    out = tmp_path / "out"
    proc = _spawn(["fit", PLANAR, "--system", PLANAR / "system.toml", "--free", "C_T",
                   "dCN_dalpha", "m_ay", "I_a", "omega.bias[0]", "--out", out,
                   "--no-plot", "--no-cache"])  # fmt: skip
    took, err = _interrupt_after(proc, " iter ")
    assert proc.returncode == 130, err
    assert took < 4.0, (took, err)
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    best = out / "best-iterate.json"
    assert last.startswith("kitejax: interrupted (Ctrl-C); best iterate so far"), err
    assert str(best) in last
    doc = json.loads(best.read_text())
    assert doc["status"] == "interrupted"
    assert set(doc["parameters"]) == {"C_T", "dCN_dalpha", "m_ay", "I_a",
                                      "omega.bias[0]"}  # fmt: skip
    assert all(np.isfinite(v) for v in doc["parameters"].values())
    assert not (out / "fit.json").exists()


def test_ctrl_c_during_the_compilation_even_with_sigint_ignored(
    tmp_path, tiny_fit_system
):
    """Ctrl-C while XLA compiles (the main thread is inside the compiler, where Python
    cannot raise KeyboardInterrupt): one line and exit 130 within a few seconds, also
    for a process started with SIGINT ignored."""
    proc = _spawn(["fit", PLANAR, "--system", tiny_fit_system, "--out",
                   tmp_path / "out", "--no-cache", "--no-plot"],
                  ignore_sigint=True)  # fmt: skip
    took, err = _interrupt_after(proc, "compiling")
    assert proc.returncode == 130, err
    assert took < 4.0, (took, err)
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == (
        "kitejax: interrupted (Ctrl-C); no iterate yet, nothing written"
    )


# -- the fit window and the start-state note ---------------------------------------------
def test_fit_window_follows_the_latency(tmp_path):
    """The documented `[fit] t0 = 5.0` on the canopy drop (GNSS latency 0.1 s): the
    window is cut at the measured instants, so the record's span check holds; cut at
    the stamps (the old behaviour) it fails."""
    import argparse

    from kitejax._toml import load_toml
    from kitejax.cli._fit import _fit_records, load_log_arg, read_fit_table
    from kitejax.config._system_file import load_system
    from kitejax.identify._records import prepare_records, record_grids

    system_file = _fit_table(tmp_path, "t0 = 5.0")
    doc = load_toml(system_file)
    system = load_system(doc)
    table = read_fit_table(doc, len(system.state_names()))
    log, map_path = load_log_arg(DROP)
    assert log["gnss_pos"].latency == pytest.approx(0.1)
    args = argparse.Namespace(system=str(system_file), validate=None)
    _, records, *_ = _fit_records(args, system, doc, table, [str(DROP)],
                                  [(log, map_path)])  # fmt: skip
    rec = records[0]
    for ch in rec.log:
        assert ch.model_times[0] >= 5.0 and ch.model_times[0] < 5.2, ch
    # the start comes from the log at t0 (the scenario's is at t = 0)
    first = log["gnss_pos"].restrict(5.1, 60.0).values[0]
    np.testing.assert_allclose(np.asarray(rec.y0)[:3], first)
    rs = prepare_records(system, [rec])
    _, spans, _ = record_grids(system, rs, _Cfg())  # no error
    assert spans[0][0] == 5.0
    with pytest.raises(ValueError, match="outside the simulated span"):
        log.restrict(5.0, 60.0).check_within(5.0, 60.0)


class _Cfg:  # the simulation settings record_grids reads (one segment: unused)
    rtol, atol, max_steps, solver = 1e-7, 1e-9, 10_000, None


def test_initial_state_note_only_when_the_position_is_fixed():
    """The note "initial position is ... m from the log's first sample" is made when
    the position is fixed, not when the fit frees it (by name or free_initial)."""
    import jax.numpy as jnp

    from kitejax import FitRecord
    from kitejax.config._system_file import load_system
    from kitejax.identify._parameters import resolve_parameters
    from kitejax.identify._records import initial_state_warnings, prepare_records
    from kitejax.logs._channel_map import load_log

    system = load_system(AXISYM / "system.toml")
    truth = json.loads((AXISYM / "truth.json").read_text())
    y0 = np.asarray(truth["y0"], dtype=float)
    y0[:3] += [150.0, -140.0, 20.0]  # 206 m off
    log = load_log(AXISYM)
    rs = prepare_records(system, [FitRecord(log, jnp.asarray(y0))])

    def notes(free):
        resolved = resolve_parameters(system, rs.records, free,
                                      measurements=rs.measurements)  # fmt: skip
        return initial_state_warnings(system, rs, resolved=resolved)

    (msg,) = notes(["lambda_22"])
    assert "the initial position is 20" in msg and "'gnss_pos'" in msg
    assert notes(["lambda_22", "y0.x_N", "y0.y_E", "y0.z_D"]) == []
    assert len(notes(["lambda_22", "y0.z_D"])) == 1  # one entry cannot absorb it
    assert initial_state_warnings(system, rs, free=True) == []


def test_best_iterate_values_are_computed_on_the_host_like_the_problem():
    """The best iterate kept for Ctrl-C is converted with numpy (no device work while
    a step runs): the same values as the fit problem's own transform."""
    import types

    import jax.numpy as jnp

    from kitejax.identify._problem import _Problem
    from kitejax.identify._solver import physical_host

    kinds = ["log", "upperlog", "logistic", "none"]
    fake = types.SimpleNamespace(
        unknowns=tuple(types.SimpleNamespace(transform=k, name=k) for k in kinds),
        tr_a=jnp.array([2.0, 0.5, 3.0, 1.5]),
        tr_b=jnp.array([0.1, 4.0, -1.0, 0.0]),
    )
    theta = np.array([0.3, -0.7, 1.2, -2.0])
    want = np.asarray(_Problem.physical(fake, jnp.asarray(theta)))
    np.testing.assert_allclose(physical_host(fake, theta), want, rtol=1e-14)
    np.testing.assert_allclose(want[0], 0.1 + 2.0 * np.exp(0.3))  # independent value


def test_a_fits_warnings_are_printed_once(monkeypatch, capsys):
    """A warning the fit raises and also reports in its result is printed once (in
    the parameter table, not again on stderr); one it does not report is printed on
    stderr, once, as `warning: <text>`."""
    import argparse
    import types

    import kitejax.identify._fit as fit_module
    from kitejax.cli._fit import _run_fit

    reported = "record 0: the initial position is 209 m from the log's first sample"

    def fake_fit(*a, **kw):
        warnings.warn(reported, fit_module.FitWarning, stacklevel=1)
        warnings.warn("a numerical note", RuntimeWarning, stacklevel=1)
        warnings.warn("a numerical note", RuntimeWarning, stacklevel=1)
        return types.SimpleNamespace(warnings=[reported], uncertainty=None)

    monkeypatch.setattr(fit_module, "fit", fake_fit)
    with warnings.catch_warnings(), warnings_once():
        warnings.simplefilter("default")
        res = _run_fit(None, [None], [], {}, argparse.Namespace(), None, True, "out")
    assert res.warnings == [reported]
    assert capsys.readouterr().err == "warning: a numerical note\n"
