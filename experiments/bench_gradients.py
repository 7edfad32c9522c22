"""Benchmark: derivatives of 60 s canopy trajectories against the forward simulation.

The 6-DOF canopy with payload (`data/systems/canopy_payload.toml`), 60 s from 1000 m
with a brake/turn schedule, Tsit5 rtol 1e-8, atol 1e-10, 601 saved points (as
`experiments/bench_canopy.py`). In one process (later calls; compile separately):

1. reverse-mode gradient (`jax.value_and_grad`) of a scalar trajectory loss in five
   parameters (kitejax's discrete adjoint, `adjoint="discrete"`; its continuous
   adjoint, `adjoint="interpolated"`; diffrax's
   `RecursiveCheckpointAdjoint`: the default, a smaller `max_steps`, no ground event,
   more checkpoints), against the forward simulation,
   beside the same gradient in forward mode and central finite differences (time and
   agreement);
2. the forward-mode Jacobian (`diffrax.ForwardMode`, `jax.jacfwd`) of a record's
   residuals (three positions and three angular rates at 601 times against a
   perturbed "measured" record) with respect to 20 parameters, against the forward
   simulation, beside a central-difference Jacobian.

    python experiments/bench_gradients.py [--repeats 3] [--quick] [--write-docs]

With `--write-docs` the table also replaces this benchmark's block of
`docs/benchmarks.md`.
"""

import argparse
import json
import os

from _bench_common import load_line, timed

_p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
_p.add_argument("--repeats", type=int, default=3)
_p.add_argument(
    "--quick", action="store_true", help="only the default, discrete and interpolated"
)
_p.add_argument("--write-docs", action="store_true",
                help="write the table into docs/benchmarks.md")  # fmt: skip
ARGS = _p.parse_args()

import diffrax  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
FILE = os.path.join(HERE, "..", "data", "systems", "canopy_payload.toml")
OUT = os.path.join(HERE, "out", "bench_gradients")
T1, RTOL, ATOL = 60.0, 1e-8, 1e-10
TS = jnp.linspace(0.0, T1, 601)
CTRL = kj.ControlSchedule(
    [0.0, 20.0, 21.0, 60.0], [0.0, 0.0, 0.2, 0.2], [0.0, 0.0, 0.03, 0.03]
)
Y0 = kj.canopy_initial_state(
    (0.0, 0.0, -1000.0), seed_angles=(0.25, 0.1, 0.0), v_body=(4.5, 10.0, 0.0)
)
LOSS_NAMES = ["lambda_11", "lambda_26", "C_x[const]", "C_y[a1]", "mass"]
JAC_NAMES = [
    "lambda_11", "lambda_22", "lambda_33", "lambda_44", "lambda_55", "lambda_66",
    "lambda_26", "lambda_35", "C_x[const]", "C_x[a1]", "C_x[d1]", "C_y[const]",
    "C_y[a1]", "C_y[d1]", "m_z[const]", "m_z[a1]", "m_z[d1]", "m_x[b1]", "C_z[b1]",
    "mass",
]  # fmt: skip


def sim(system, pv, names, **kw):
    return kj.simulate(
        system.with_parameters(names, pv), Y0, 0.0, T1, ts=TS, controls=CTRL,
        rtol=RTOL, atol=ATOL, **kw,
    )  # fmt: skip


def loss_of(system, **kw):
    def loss(pv):
        return jnp.sum(sim(system, pv, LOSS_NAMES, **kw).ys[:, :3] ** 2) * 1e-6

    return loss


def central_fd(fn, p, rel=1e-6):
    """Central differences with steps `rel |p_i|`: `(derivative, number of calls)`."""
    cols = []
    for i in range(p.shape[0]):
        h = rel * max(abs(float(p[i])), 1e-3)
        e = jnp.zeros_like(p).at[i].set(h)
        cols.append((fn(p + e) - fn(p - e)) / (2 * h))
    return jnp.stack(cols, axis=-1), 2 * p.shape[0]


def main():
    system = kj.load_system(FILE)
    res = {"machine": load_line()}
    p5 = system.get_parameters(LOSS_NAMES)

    fwd = jax.jit(lambda pv: sim(system, pv, LOSS_NAMES).ys)
    _, first, t_fwd, c_fwd = timed(lambda: fwd(p5), ARGS.repeats)
    steps = int(jax.jit(lambda pv: sim(system, pv, LOSS_NAMES).num_steps)(p5))
    res["forward_simulation"] = dict(wall_s=t_fwd, cpu_s=c_fwd, compile_s=first - t_fwd,
                                     steps=steps)  # fmt: skip

    # Reverse mode. Measured on this machine: diffrax's checkpoint count
    # (default ~sqrt(2 max_steps) = 446; 64 or 4096 explicitly) changed nothing beyond
    # noise; a smaller max_steps bound and leaving out the ground-impact event (which
    # the 60 s run from 1000 m never reaches) each took ~25 % off.
    variants = {
        "default (max_steps 100000, ground event)": dict(),
        'adjoint="discrete" (kitejax discrete adjoint)': dict(adjoint="discrete"),
        # The continuous adjoint (its own backward steps, Dopri8, rtol 1e-6).
        'adjoint="interpolated" (kitejax continuous adjoint)': dict(
            adjoint="interpolated"
        ),
    }
    if not ARGS.quick:
        variants["max_steps 8192"] = dict(max_steps=8192)
        variants["no ground event (stop_at_ground=False)"] = dict(stop_at_ground=False)
        variants[f"checkpoints 4096 (>= {steps} steps)"] = dict(
            adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=4096)
        )
    grads = {}
    for label, kw in variants.items():
        vg = jax.jit(jax.value_and_grad(loss_of(system, **kw)))
        (val, g), first, t, c = timed(lambda vg=vg: vg(p5), ARGS.repeats)
        grads[label] = np.asarray(g)
        res[f"reverse_grad: {label}"] = dict(
            wall_s=t, cpu_s=c, compile_s=first - t, ratio_to_forward_wall=t / t_fwd,
            ratio_to_forward_cpu=c / c_fwd)  # fmt: skip
    # The same gradient in forward mode (five tangents: diffrax.ForwardMode, jacfwd).
    vg_f = jax.jit(jax.jacfwd(loss_of(system, adjoint="forward")))
    g_f, first, t, c = timed(lambda: vg_f(p5), ARGS.repeats)
    grads["forward mode (ForwardMode, jacfwd, 5 tangents)"] = np.asarray(g_f)
    res["gradient: forward mode (ForwardMode, jacfwd, 5 tangents)"] = dict(
        wall_s=t, cpu_s=c, compile_s=first - t, ratio_to_forward_wall=t / t_fwd,
        ratio_to_forward_cpu=c / c_fwd)  # fmt: skip
    loss_j = jax.jit(loss_of(system))
    (g_fd, n_calls), t_fd, c_fd = _fd_timed(lambda: central_fd(loss_j, p5))
    ref = grads[next(iter(grads))]
    res["gradient: central differences (rel step 1e-6)"] = dict(
        wall_s=t_fd, cpu_s=c_fd, ratio_to_forward_wall=t_fd / t_fwd,
        ratio_to_forward_cpu=c_fd / c_fwd, calls=n_calls,
        max_rel_diff_to_reverse=float(np.max(np.abs(np.asarray(g_fd) - ref)
                                             / np.abs(ref))))  # fmt: skip
    for label, g in grads.items():
        key = f"reverse_grad: {label}" if f"reverse_grad: {label}" in res else (
            f"gradient: {label}")  # fmt: skip
        res[key]["max_rel_diff_to_default"] = float(np.max(np.abs(g - ref) / np.abs(ref)))
        res[key]["max_rel_diff_to_fd"] = float(np.max(np.abs(g - g_fd) / np.abs(g_fd)))

    # Forward-mode Jacobian of a record's residuals, 20 parameters.
    p20 = system.get_parameters(JAC_NAMES)
    truth = sim(system, p20 * 1.02, JAC_NAMES).ys

    def residuals(pv, **kw):
        ys = sim(system, pv, JAC_NAMES, **kw).ys
        return jnp.concatenate([(ys[:, :3] - truth[:, :3]).ravel(),
                                (ys[:, 10:] - truth[:, 10:]).ravel()])  # fmt: skip

    r_fwd = jax.jit(residuals)
    _, first, t_r, c_r = timed(lambda: r_fwd(p20), ARGS.repeats)
    jac = jax.jit(jax.jacfwd(lambda pv: residuals(pv, adjoint="forward")))
    J, first, t_j, c_j = timed(lambda: jac(p20), ARGS.repeats)
    (J_fd, n_calls), t_jfd, c_jfd = _fd_timed(lambda: central_fd(r_fwd, p20))
    scale = np.abs(np.asarray(J)).max(axis=0)
    col_diff = np.abs(np.asarray(J_fd) - np.asarray(J)).max(axis=0) / scale
    res["residual_simulation (20-parameter record)"] = dict(wall_s=t_r, cpu_s=c_r)
    res["forward_jacobian: ForwardMode jacfwd, 20 parameters"] = dict(
        wall_s=t_j, cpu_s=c_j, compile_s=first - t_j, ratio_to_forward_wall=t_j / t_r,
        ratio_to_forward_cpu=c_j / c_r, shape=list(J.shape))  # fmt: skip
    res["forward_jacobian: central differences (rel step 1e-6)"] = dict(
        wall_s=t_jfd, cpu_s=c_jfd, ratio_to_forward_wall=t_jfd / t_r,
        ratio_to_forward_cpu=c_jfd / c_r, calls=n_calls,
        max_col_rel_diff_to_forward_mode=float(np.max(col_diff)))  # fmt: skip
    report(res)


def _fd_timed(fn):
    import time

    fn()  # compile
    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0, time.process_time() - c0


def report(res):
    print(f"\ncanopy 60 s, Tsit5 rtol {RTOL}, 601 saves; {res['machine']}")
    print(f"{'case':64s} {'wall s':>8s} {'cpu s':>8s} {'x fwd':>7s} {'cpu x':>7s} "
          f"{'compile':>8s}  agreement")  # fmt: skip
    for name, r in res.items():
        if not isinstance(r, dict):
            continue
        agree = {k: v for k, v in r.items() if k.startswith("max_")}
        print(f"{name:64s} {r['wall_s']:8.3f} {r['cpu_s']:8.3f} "
              f"{r.get('ratio_to_forward_wall', 1.0):7.2f} "
              f"{r.get('ratio_to_forward_cpu', 1.0):7.2f} "
              f"{r.get('compile_s', np.nan):8.1f}  "
              + " ".join(f"{k}={v:.2g}" for k, v in agree.items()))  # fmt: skip
    os.makedirs(OUT, exist_ok=True)
    kj.atomic_write_text(os.path.join(OUT, "bench.json"), json.dumps(res, indent=2))
    table = markdown_table(res)
    kj.atomic_write_text(os.path.join(OUT, "table.md"), table + "\n")
    print(f"wrote {os.path.abspath(OUT)}")
    if ARGS.write_docs:
        from _bench_common import write_docs

        flags = f"--repeats {ARGS.repeats}" + (" --quick" if ARGS.quick else "")
        print(write_docs("bench_gradients", table,
                         f"python experiments/bench_gradients.py {flags}"))  # fmt: skip


def _agreement(r: dict) -> str:
    if "max_rel_diff_to_default" in r and r["max_rel_diff_to_default"] == 0.0:
        return "reference"
    for key, text in (("max_rel_diff_to_default", "max rel. diff. to the default"),
                      ("max_rel_diff_to_reverse", "max rel. diff. to reverse mode"),
                      ("max_col_rel_diff_to_forward_mode",
                       "max column rel. diff. to forward mode")):  # fmt: skip
        if key in r:
            return f"{text} {r[key]:.2g}"
    return ""


def markdown_table(res: dict) -> str:
    """Every case with its CPU time, its ratio to the forward run and its agreement."""
    rows = [
        "| derivative | CPU time | x forward (CPU) | agreement |",
        "|---|---|---|---|",
    ]
    for name, r in res.items():
        if not isinstance(r, dict):
            continue
        label = name.replace("reverse_grad: ", "reverse mode, ").replace("_", " ")
        ratio = r.get("ratio_to_forward_cpu", 1.0)
        rows.append(f"| {label} | {r['cpu_s']:.3g} s | {ratio:.3g} | {_agreement(r)} |")
    return "\n".join(rows)


if __name__ == "__main__":
    main()
