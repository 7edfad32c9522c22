"""Monte Carlo over several processes (jax.distributed, two local CPU processes) and
over four host devices (sharded batch): the same members and results as one
unsharded process."""

import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest

HERE = pathlib.Path(__file__).resolve().parent
WORKER = HERE / "_mc_worker.py"
ROOT = HERE.parents[1]


def _env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("XLA_FLAGS", None)
    env.update(extra)
    return env


def _single(tmp_path):
    out = tmp_path / "single.npz"
    subprocess.run([sys.executable, str(WORKER), str(out), "single"], env=_env(),
                   check=True, timeout=600)  # fmt: skip
    return np.load(out)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _same(a, b):
    np.testing.assert_array_equal(a["values"], b["values"])
    np.testing.assert_array_equal(a["success"], b["success"])
    for k in a.files:
        if k.startswith("q_"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-12, err_msg=k)


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    address = f"127.0.0.1:{_free_port()}"
    outs = [tmp_path / f"p{i}.npz" for i in range(2)]
    procs = [
        subprocess.Popen(
            [sys.executable, str(WORKER), str(outs[i]), "split", address, "2", str(i)],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )  # fmt: skip
        for i in range(2)
    ]
    logs = [p.communicate(timeout=600)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), "\n".join(logs)
    single = _single(tmp_path)
    ran = []
    for out in outs:
        r = np.load(out)
        assert int(r["process_count"]) == 2
        _same(r, single)  # each process holds the gathered whole
        ran.append(r["ran"])
    # ... but simulated only its own slice: 6 + 5 members, together the design.
    assert [x.shape[0] for x in ran] == [6, 5]
    np.testing.assert_array_equal(np.concatenate(ran), single["values"])


@pytest.mark.slow
def test_sharded_over_four_host_devices(tmp_path):
    out = tmp_path / "sharded.npz"
    env = _env(XLA_FLAGS="--xla_force_host_platform_device_count=4")
    subprocess.run([sys.executable, str(WORKER), str(out), "sharded"], env=env,
                   check=True, timeout=600)  # fmt: skip
    r = np.load(out)
    np.testing.assert_allclose(r["q_swing_amplitude_deg"], r["unsharded"], rtol=1e-9)
    _same(r, _single(tmp_path))
