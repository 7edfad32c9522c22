"""`kitejax simulate` shared by the 6-DOF kinds: run a system file's case and write
its CSV (the per-kind commands add their own columns, summary and figure)."""

from __future__ import annotations

import io
import os

import jax.numpy as jnp
import numpy as np

from .._atomic import atomic_write_text, check_not_input
from .._stages import stage
from ..analysis._simulate import simulate

__all__ = ["columns", "run_case", "write_csv"]

OUTPUT_FILES = ("trajectory.csv", "summary.json", "trajectory.png")


def run_case(system, case, doc, args):
    """Simulate a loaded case (`y0`, `t1`, `n_save`, `controls`, `rtol`, `atol`,
    `max_steps`, `name`) with the command line's `--t1` and `--out`.

    **Returns:** `(trajectory, outputs, valid mask, output folder, output file paths)`.

    **Raises:** `ValueError` for `--t1 <= 0`, an output that is an input, or a failed
    simulation (naming the file and the solver's result).
    """
    t1 = case.t1 if getattr(args, "t1", None) is None else float(args.t1)
    if not t1 > 0:
        raise ValueError(f"--t1 must be > 0, got {t1!r}")
    out_dir = args.out or os.path.join("out", case.name)
    files = [os.path.join(out_dir, n) for n in OUTPUT_FILES]
    check_not_input(files, [doc.path])
    ts = jnp.linspace(0.0, t1, case.n_save)
    jumps = None if case.controls is None else case.controls.jump_times()
    with stage("simulating"):
        tr = simulate(system, case.y0, 0.0, t1, ts=ts, controls=case.controls,
                      rtol=case.rtol, atol=case.atol, max_steps=case.max_steps,
                      jump_ts=jumps, throw=False)  # fmt: skip
        ok = bool(tr.success)
    if not ok:
        raise ValueError(f"{doc.path}: the simulation failed ({tr.result})")
    with stage("outputs along the trajectory"):
        out = tr.outputs(system, case.controls)
        valid = np.asarray(tr.valid)
    return tr, out, valid, out_dir, files


def write_csv(path: str, t, cols: list[str], data: list) -> None:
    """Write columns `t, *cols` (one array each, same length) atomically."""
    with stage("writing"):
        buf = io.StringIO()
        np.savetxt(buf, np.stack([np.asarray(t), *data], axis=1), delimiter=",",
                   header=",".join(["t", *cols]), comments="", fmt="%.10g")  # fmt: skip
        atomic_write_text(path, buf.getvalue())


def columns(out: dict, keys, ok) -> tuple[list[str], list]:
    """The named outputs at the valid samples as CSV columns: a scalar output is one
    column `k`, a vector output one column `k[j]` per component."""
    cols, data = [], []
    for k in keys:
        v = np.asarray(out[k])[ok]
        if v.ndim == 1:
            cols.append(k)
            data.append(v)
        else:
            for j in range(v.shape[1]):
                cols.append(f"{k}[{j}]")
                data.append(v[:, j])
    return cols, data
