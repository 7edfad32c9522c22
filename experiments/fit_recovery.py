"""Acceptance of the output-error fit on the bundled virtual 60 s canopy drop.

1. Recovery: ~20 free parameters (aerodynamic weights, several lambda_ij, initial
   state, IMU biases) started +-30 % off the truth: every estimate within 3 standard
   errors of the truth; the worst z-score is printed.
2. Speed: wall time including compilation, iterations, model evaluations; the same fit
   with finite-difference Jacobians (time and result) for the ratio.
3. Calibration (`--calibration N`, default 50): N noise realisations regenerated with
   `kitejax make-drop` (same scenario and sensors, seeds 1000..), each fitted from the
   truth; the empirical scatter of every estimate against its mean standard error
   (plain and coloured-corrected).

Run: .venv/bin/python experiments/fit_recovery.py [--calibration N] [--skip-fd]
Writes experiments/out/fit_recovery/ (printed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shlex
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from kitejax import (  # noqa: E402
    FitRecord,
    atomic_write_text,  # noqa: E402
    fit,
    format_table,
    load_log,  # noqa: E402
    load_system,  # noqa: E402
    write_report,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "data", "virtual", "canopy_drop_60s")
OUT = os.path.join(ROOT, "experiments", "out", "fit_recovery")
if "--out" in sys.argv:  # a separate folder for a parallel run (e.g. the FD comparison)
    OUT = sys.argv[sys.argv.index("--out") + 1]


def choose_free(system, truth: dict) -> list[str]:
    """Aero weights (all), the apparent masses that are nonzero in the truth (up to 6),
    the initial velocity and rates, and the IMU biases the truth drew."""
    refs = system.parameter_refs()
    params = truth["parameters"]
    aero = [
        n for n in refs if re.match(r"^[Cm]_[xyzTNm]\[", n) and abs(params.get(n, 0)) > 0
    ]
    lam = [n for n in refs if n.startswith("lambda_") and abs(params.get(n, 0)) > 1e-9]
    # Prefer the diagonal entries and the couplings a swing excites.
    order = [
        "lambda_11",
        "lambda_22",
        "lambda_33",
        "lambda_26",
        "lambda_35",
        "lambda_55",
        "lambda_66",
        "lambda_44",
    ]
    lam = [n for n in order if n in lam][:5]
    y0 = ["y0.u", "y0.v", "y0.w", "y0.p", "y0.q", "y0.r"]
    biases = [
        n
        for n, v in truth.get("measurement_parameters", {}).items()
        if ".bias[" in n
        and abs(v) > 0
        and (n.startswith("gyro") or n.startswith("imu") or "accel" in n or "rate" in n)
    ]
    return aero + lam + y0 + biases


def perturbed_start(system, free, truth, y0_true, rng):
    sys_names = [n for n in free if n in system.parameter_refs()]
    true_vals = np.array([truth["parameters"][n] for n in sys_names])
    signs = rng.choice([-1.0, 1.0], size=len(sys_names))
    start = system.with_parameters(sys_names, true_vals * (1 + 0.3 * signs))
    y0 = np.array(y0_true, float)
    y0[7:13] = y0[7:13] * (1 + 0.3 * rng.choice([-1.0, 1.0], size=6))
    return start, y0


def truth_values(names, truth, y0_true, system):
    aliases = {n.split()[0]: i for i, n in enumerate(system.state_names())}
    out = []
    for n in names:
        if n in truth["parameters"]:
            out.append(truth["parameters"][n])
        elif n.startswith("y0."):
            out.append(y0_true[aliases[n[3:]]])
        elif n in truth.get("measurement_parameters", {}):
            out.append(truth["measurement_parameters"][n])
        else:
            out.append(np.nan)
    return np.array(out, float)


def known_controls(system, folder: str):
    from kitejax import load_toml, scenario_from_doc

    return scenario_from_doc(system, load_toml(os.path.join(folder, "system.toml")))[3]


def regenerate(seed: int, folder: str) -> str:
    """Re-run the bundled folder's make-drop command with another seed into `folder`."""
    from kitejax.cli import main as cli

    readme = open(os.path.join(DATA, "README.md")).read()
    m = re.search(r"kitejax make-drop [^\n`]+", readme)
    argv = shlex.split(m.group(0))[1:]
    i = argv.index("--out")
    argv[i + 1] = folder
    j = argv.index("--seed")
    argv[j + 1] = str(seed)
    if cli(argv) != 0:
        raise RuntimeError(f"make-drop failed for seed {seed}")
    return folder


def calibration_figure(path, names, est, std_c, std_p):
    """Scatter / bound ratio per parameter (with the +-30 % band and the sampling
    band of a standard deviation from n fits) and the pooled z-scores."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = est.shape[0]
    scatter = est.std(axis=0, ddof=1)
    rc = scatter / std_c.mean(axis=0)
    rp = scatter / std_p.mean(axis=0)
    fig, (a1, a2) = plt.subplots(
        1, 2, figsize=(14, 5.5), gridspec_kw=dict(width_ratios=[3, 1])
    )
    x = np.arange(len(names))
    a1.axhspan(0.7, 1.3, color="0.9", label="+-30 %")
    band = 1.96 / np.sqrt(2 * (n - 1))
    a1.axhspan(1 - band, 1 + band, color="0.75", label=f"95 % sampling band (n={n})")
    a1.plot(x, rc, "o", color="C0", label="scatter / mean std (coloured-corrected)")
    a1.plot(x, rp, "x", color="C3", label="scatter / mean std (plain CRB)")
    a1.axhline(1.0, color="k", lw=0.8)
    a1.set_xticks(x, names, rotation=70, fontsize=8)
    a1.set_ylabel("empirical scatter / standard error")
    a1.set_title(f"calibration over {n} noise realisations")
    a1.legend(fontsize=8, loc="upper left")
    z = (est / std_c).ravel()
    zz = np.linspace(-4, 4, 200)
    a2.hist(z, bins=40, range=(-4, 4), density=True, color="C0", alpha=0.6)
    a2.plot(zz, np.exp(-0.5 * zz**2) / np.sqrt(2 * np.pi), "k", label="N(0, 1)")
    a2.set_xlabel("(estimate - truth) / std (all parameters)")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def noise_model(log, white: bool):
    """The log as loaded (stated noise models: GLS), or with white-noise weighting."""
    if not white:
        return log
    chans = {
        c.name: dataclasses.replace(c, markov_sigma=None, markov_tau=None) for c in log
    }
    return dataclasses.replace(log, channels=chans)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calibration", type=int, default=50)
    ap.add_argument("--skip-fd", action="store_true")
    ap.add_argument(
        "--white",
        action="store_true",
        help="ignore the channels' stated Gauss-Markov noise (white-noise weighting, "
        "for comparison with the generalised least squares default)",
    )
    ap.add_argument("--out", default=OUT)
    ap.add_argument(
        "--start-at-truth",
        action="store_true",
        help="main fit from the truth (e.g. for a calibration-only run)",
    )
    ap.add_argument(
        "--horizons",
        type=float,
        nargs="*",
        default=[10.0, 20.0, 30.0, 45.0],
        help="growing-horizon continuation of the main fit (s)",
    )
    args = ap.parse_args()
    if not os.path.isdir(DATA):
        print(f"bundled virtual drop {DATA} not found", file=sys.stderr)
        return 1
    os.makedirs(OUT, exist_ok=True)
    print(f"writing to {OUT}")
    with open(os.path.join(DATA, "truth.json")) as f:
        truth = json.load(f)
    system_true = load_system(os.path.join(DATA, "system.toml"))
    log = noise_model(load_log(DATA), args.white)
    y0_true = np.array(truth["y0"])
    free = choose_free(system_true, truth)
    print(f"{len(free)} free parameters: {free}")
    # Random +-30 % signs. Single shooting needs a start whose simulation survives the
    # 60 s: this canopy is spirally unstable, and for some sign patterns (e.g. seeds 1,
    # 3, 7 of this generator) the start trajectory diverges into a spiral dive that no
    # solver step budget integrates; seed 2 is the first that starts.
    rng = np.random.default_rng(2)
    start, y0_start = perturbed_start(system_true, free, truth, y0_true, rng)
    if args.start_at_truth:
        start, y0_start = system_true, y0_true
    # The known control inputs (brake step, steering doublet) are the scenario's, in
    # the folder's system.toml (the log has no control channel).
    controls = known_controls(system_true, DATA)
    rec = FitRecord(log, y0_start, t0=truth["t0"], controls=controls)

    t0 = time.perf_counter()
    # From +-30 % the 60 s start trajectory is far from the data (this canopy is
    # unstable): fit 10, 20, 30, 45 s of the record first (growing horizon).
    res = fit(
        start, rec, free, progress=True, max_sim_steps=10_000, horizons=args.horizons
    )
    wall = time.perf_counter() - t0
    write_report(res, os.path.join(OUT, "fit"), inputs={"log": DATA})
    print(format_table(res))
    u = res.uncertainty
    m = res.n_physical
    tv = truth_values(res.names[:m], truth, y0_true, system_true)
    z_plain = (res.values[:m] - tv) / u.std
    z_col = (res.values[:m] - tv) / u.std_coloured
    print(
        "\nparameter             truth        estimate     std(col)    z(col)  z(plain)"
    )
    for i in range(m):
        print(
            f"{res.names[i]:<18} {tv[i]:>12.5g} {res.values[i]:>12.5g} "
            f"{u.std_coloured[i]:>11.3g} {z_col[i]:>8.2f} {z_plain[i]:>8.2f}"
        )
    worst = int(np.nanargmax(np.abs(z_col)))
    summary = dict(
        free=free,
        n_free=len(free),
        status=res.status,
        wall_time_s=wall,
        iterations=res.n_iterations,
        model_evaluations=res.n_evaluations,
        worst_z_coloured=float(z_col[worst]),
        worst_z_plain=float(np.nanmax(np.abs(z_plain))),
        worst_parameter=res.names[worst],
        all_within_3_std=bool(np.all(np.abs(z_col) < 3)),
        z_coloured=dict(zip(res.names[:m], map(float, z_col), strict=True)),
        condition_number=float(u.condition_number),
        warnings=u.warnings,
    )
    print(
        f"\nfit: {wall:.1f} s wall (incl. compile), {res.n_iterations} iterations, "
        f"{res.n_evaluations} model evaluations; worst |z| = {abs(z_col[worst]):.2f} "
        f"({res.names[worst]})"
    )

    if not args.skip_fd:
        t0 = time.perf_counter()
        res_fd = fit(
            start,
            rec,
            free,
            jac="fd",
            progress=True,
            uncertainty=False,
            max_sim_steps=10_000,
            horizons=args.horizons,
        )
        wall_fd = time.perf_counter() - t0
        diff = np.abs(res_fd.values[:m] - res.values[:m]) / u.std_coloured
        summary.update(
            fd_wall_time_s=wall_fd,
            fd_iterations=res_fd.n_iterations,
            fd_status=res_fd.status,
            fd_time_ratio=wall_fd / wall,
            fd_max_difference_in_std=float(np.max(diff)),
        )
        print(
            f"finite-difference Jacobians: {wall_fd:.1f} s ({wall_fd / wall:.2f}x), "
            f"{res_fd.n_iterations} iterations, status {res_fd.status}, largest "
            f"difference from the exact-Jacobian fit {np.max(diff):.3f} std"
        )

    if args.calibration > 0:
        est, std_p, std_c, walls = [], [], [], []
        sys_names = [n for n in free if n in system_true.parameter_refs()]
        for s in range(args.calibration):
            folder = os.path.join(OUT, "realisations", f"seed{1000 + s}")
            regenerate(1000 + s, folder)
            lg = noise_model(load_log(folder), args.white)
            tr = json.load(open(os.path.join(folder, "truth.json")))
            r0 = FitRecord(
                lg,
                np.array(tr["y0"]),
                t0=tr["t0"],
                controls=known_controls(system_true, folder),
            )
            st = system_true.with_parameters(
                sys_names, np.array([tr["parameters"][n] for n in sys_names])
            )
            t1 = time.perf_counter()
            rs = fit(st, r0, free, progress=None, max_sim_steps=10_000)
            if not rs.converged:
                print(f"realisation {s}: {rs.status}: {rs.message}", flush=True)
            walls.append(time.perf_counter() - t1)
            tvs = truth_values(rs.names[:m], tr, np.array(tr["y0"]), system_true)
            est.append(rs.values[:m] - tvs)
            std_p.append(rs.uncertainty.std)
            std_c.append(rs.uncertainty.std_coloured)
            print(
                f"realisation {s}: {rs.status}, {rs.n_iterations} it, {walls[-1]:.1f} s",
                flush=True,
            )
            np.savez(
                os.path.join(OUT, "calibration_partial.npz"),
                est=np.array(est),
                std_p=np.array(std_p),
                std_c=np.array(std_c),
                names=np.array(res.names[:m]),
            )
        est, std_p, std_c = np.array(est), np.array(std_p), np.array(std_c)
        scatter = est.std(axis=0, ddof=1)
        calibration_figure(
            os.path.join(OUT, "calibration.png"), res.names[:m], est, std_c, std_p
        )
        ratio_c = scatter / std_c.mean(axis=0)
        ratio_p = scatter / std_p.mean(axis=0)
        print("\ncalibration: empirical scatter / mean standard error")
        print("parameter            scatter     mean std(col)  ratio(col)  ratio(plain)")
        for i in range(m):
            print(
                f"{res.names[i]:<18} {scatter[i]:>11.4g} {std_c.mean(axis=0)[i]:>13.4g} "
                f"{ratio_c[i]:>10.3f} {ratio_p[i]:>12.3f}"
            )
        summary.update(
            calibration_n=int(args.calibration),
            calibration_ratio_coloured=dict(
                zip(res.names[:m], map(float, ratio_c), strict=True)
            ),
            calibration_ratio_plain=dict(
                zip(res.names[:m], map(float, ratio_p), strict=True)
            ),
            calibration_within_30pct=bool(np.all(np.abs(ratio_c - 1) < 0.3)),
            calibration_mean_fit_s=float(np.mean(walls)),
            calibration_mean_bias_in_std=dict(
                zip(res.names[:m], map(float, est.mean(axis=0) / scatter), strict=True)
            ),
        )
    atomic_write_text(
        os.path.join(OUT, "summary.json"), json.dumps(summary, indent=1) + "\n"
    )
    print(
        json.dumps(
            {k: v for k, v in summary.items() if not isinstance(v, dict)}, indent=1
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
