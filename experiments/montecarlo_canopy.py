"""Monte Carlo and sensitivities of a round-canopy cargo drop (canopy_payload_mc.toml).

1. Monte Carlo: the file's `[montecarlo]` table (C_T and C_N spread and correlated,
   wind speed and direction, release altitude and swing, mass), 1,000
   members from 1000 m to the ground; landing footprint with 1/2/3-sigma ellipses,
   histograms, timings (compile separately).
2. First-order propagation as an independent check of the footprint: the autodiff
   Jacobian of the landing point at the nominal inputs, `J Sigma J^T` with the
   inputs' covariance, against the Monte Carlo covariance.
3. Sobol indices of the landing point, time of flight and descent rate over the
   `[sensitivity]` ranges (Saltelli design, `n (k + 2)` runs).

    .venv/bin/python experiments/montecarlo_canopy.py [--samples 1000] [--sobol 128]
"""

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
FILE = os.path.join(HERE, "..", "data", "systems", "canopy_payload_mc.toml")


def input_covariance(cfg, design):
    """Covariance of the inputs: the sample covariance of a large design (copula
    correlations included; exact for the normal ones)."""
    return np.cov(design.values.T)


def ellipse(center, cov, k, n=200):
    w, V = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, n)
    pts = (V * (k * np.sqrt(np.clip(w, 0, None)))) @ np.stack([np.cos(t), np.sin(t)])
    return center[1] + pts[1], center[0] + pts[0]  # east, north


def plot_footprint(path, res, summary, lin_cov):
    q = res.quantities
    ok = res.usable("landing_x_N")
    xs, ys = q["landing_y_E"][ok], q["landing_x_N"][ok]
    fig, ax = plt.subplots(figsize=(7, 6.3))
    sc = ax.scatter(xs, ys, c=res.design.column("wind.direction_deg")[ok], s=5,
                    cmap="coolwarm", alpha=0.8)  # fmt: skip
    fig.colorbar(sc, ax=ax, label="wind from (deg)")
    ax.plot([0], [0], "k^", ms=8, label="release")
    ell = summary["footprint"]["ellipses"]
    c = np.array(ell["center"])
    for e, col in zip(ell["ellipses"], ("C1", "C2", "C3"), strict=True):
        ex, ey = ellipse(c, np.array(ell["covariance"]), e["k"])
        ax.plot(ex, ey, col, lw=1.5, label=f"{e['k']:g}-sigma Monte Carlo (holds "
                f"{100 * e['fraction_inside']:.1f} %, Gaussian "
                f"{100 * e['probability']:.1f} %)")  # fmt: skip
    ex, ey = ellipse(lin_cov["center"], lin_cov["cov"], 2.0)
    ax.plot(ex, ey, "k--", lw=1.2, label="2-sigma, linear propagation J Sigma J^T")
    ax.set_xlabel("east y_E (m)")
    ax.set_ylabel("north x_N (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title(f"landing footprint, {summary['members']} members "
                 f"({summary['failed']} failed, {summary['not_landed']} not landed)",
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    kj.atomic_savefig(fig, path, dpi=130)
    plt.close(fig)


def plot_histograms(path, res):
    names = ["time_of_flight", "descent_rate_mean", "descent_rate_final",
             "load_factor_peak", "swing_max_deg", "swing_amplitude_deg"]  # fmt: skip
    fig, axes = plt.subplots(2, 3, figsize=(11, 5.5))
    for ax, k in zip(axes.ravel(), names, strict=True):
        x = res.quantities[k][res.usable(k)]
        ax.hist(x, bins=40, color="C0")
        for p, ls in ((5, ":"), (50, "--"), (95, ":")):
            ax.axvline(np.percentile(x, p), color="k", ls=ls, lw=0.8)
        ax.set_title(k, fontsize=9)
    fig.suptitle("quantities of interest (dashed: median, dotted: 5 / 95 %)")
    fig.tight_layout()
    kj.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def plot_sensitivities(path, names, local, sobol_idx, scales):
    qs = list(sobol_idx.quantities)
    fig, axes = plt.subplots(2, len(qs), figsize=(4.2 * len(qs), 7), squeeze=False)
    x = np.arange(len(names))
    for a, q in enumerate(qs):
        ax = axes[0, a]
        row = local.quantities.index(q)
        d = local.jacobian[row] * scales
        order = np.argsort(np.abs(d))
        ax.barh(np.arange(len(names)), d[order], color="C2")
        ax.set_yticks(np.arange(len(names)), [names[j] for j in order], fontsize=8)
        ax.axvline(0, color="k", lw=0.6)
        ax.set_title(f"{q}: d q / d theta x half range", fontsize=9)
        ax = axes[1, a]
        ax.bar(x - 0.2, sobol_idx.S1[a], 0.4, yerr=sobol_idx.S1_conf[a], capsize=2,
               label="S1")  # fmt: skip
        ax.bar(x + 0.2, sobol_idx.ST[a], 0.4, yerr=sobol_idx.ST_conf[a], capsize=2,
               label="ST")  # fmt: skip
        ax.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
        ax.set_ylim(-0.05, 1.05)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"{q}: Sobol indices", fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle("local (autodiff, nominal point) and global (Sobol) sensitivities")
    fig.tight_layout()
    kj.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def linear_footprint(cfg, design):
    """Landing-point covariance from the autodiff Jacobian: J Sigma J^T."""
    case = cfg.case
    names = list(design.names)
    # Differentiate at the inputs' means (the nominal state and parameters otherwise).
    mean = design.values.mean(axis=0)
    t = time.perf_counter()
    loc = kj.local_sensitivities(case.system, case.y0, 0.0, case.t1, names,
                                 values=mean, quantities=["landing_x_N", "landing_y_E"],
                                 **case.simulate_kwargs())  # fmt: skip
    dt = time.perf_counter() - t
    cov = loc.jacobian @ input_covariance(cfg, design) @ loc.jacobian.T
    return {"center": loc.q, "cov": cov, "jacobian": loc.jacobian, "mode": loc.mode,
            "seconds": dt}  # fmt: skip


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--sobol", type=int, default=128, help="Sobol base sample (0: off)")
    p.add_argument("--out", default=os.path.join(HERE, "out", "montecarlo_canopy"))
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)
    cfg = kj.load_montecarlo(FILE)
    case = cfg.case
    kw = dict(controls=case.controls, chunk_size=cfg.chunk_size, **case.simulate_kwargs())
    report = {"file": os.path.abspath(FILE), "devices": str(jax.devices())}

    # --- 1. Monte Carlo (the first chunk compiles: time a warm-up chunk first) ---
    design = kj.sample_design(cfg.variables, args.samples, cfg.seed, cfg.correlations)
    t = time.perf_counter()
    kj.run_montecarlo(case.system, case.y0, design.take(slice(0, cfg.chunk_size)), 0.0,
                      case.t1, progress=False, **kw)  # fmt: skip
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    res = kj.run_montecarlo(case.system, case.y0, design, 0.0, case.t1, **kw)
    t_mc = time.perf_counter() - t
    summary = kj.summarise_montecarlo(res)
    report["montecarlo"] = {
        "members": args.samples, "chunk_size": cfg.chunk_size,
        "first_chunk_incl_compile_s": t_first, "run_s": t_mc,
        "per_member_ms": 1e3 * t_mc / args.samples, "summary": summary,
    }  # fmt: skip
    print(f"Monte Carlo: {args.samples} members in {t_mc:.1f} s "
          f"({1e3 * t_mc / args.samples:.1f} ms/member; first chunk with compile "
          f"{t_first:.1f} s); failed {summary['failed']}, not landed "
          f"{summary['not_landed']}")  # fmt: skip
    fp = summary["footprint"]
    pct = fp["downrange"]["percentiles"]
    cep = fp["miss_distance"]["percentiles"]["p50"]
    print(f"  footprint: mean {np.round(fp['ellipses']['center'], 1)} m, downrange "
          f"p5/p50/p95 {pct['p5']:.0f} / {pct['p50']:.0f} / {pct['p95']:.0f} m, "
          f"crossrange std {fp['crossrange']['std']:.0f} m, CEP {cep:.0f} m")  # fmt: skip

    # --- 2. Linear propagation of the input covariance ---
    lin = linear_footprint(cfg, design)
    mc_cov = np.array(fp["ellipses"]["covariance"])
    ratio = np.sqrt(np.diag(lin["cov"]) / np.diag(mc_cov))
    report["linear_propagation"] = {
        "mode": lin["mode"], "seconds_incl_compile": lin["seconds"],
        "center": np.asarray(lin["center"]).tolist(), "covariance": lin["cov"].tolist(),
        "std_ratio_linear_over_mc": ratio.tolist(),
    }  # fmt: skip
    print(
        f"  linear J Sigma J^T ({lin['mode']} mode, {lin['seconds']:.1f} s): std "
        f"ratio to Monte Carlo (north, east) {np.round(ratio, 3)}"
    )
    plot_footprint(os.path.join(args.out, "footprint.png"), res, summary, lin)
    plot_histograms(os.path.join(args.out, "histograms.png"), res)

    # --- 3. Sobol and local sensitivities over the [sensitivity] ranges ---
    if args.sobol > 0:
        sc = kj.load_sensitivity(FILE)
        vs = [kj.Variable(n, kj.Uniform(lo, hi))
              for n, lo, hi in zip(sc.names, sc.lows, sc.highs, strict=True)]  # fmt: skip
        qs = ["landing_x_N", "landing_y_E", "time_of_flight"]
        t = time.perf_counter()
        idx, sres = kj.sobol_montecarlo(case.system, case.y0, vs, args.sobol, 0.0,
                                        case.t1, seed=sc.seed, quantities=qs,
                                        **kw)  # fmt: skip
        t_sobol = time.perf_counter() - t
        t = time.perf_counter()
        loc = kj.local_sensitivities(case.system, case.y0, 0.0, case.t1, sc.names,
                                     quantities=qs, **case.simulate_kwargs())  # fmt: skip
        t_loc = time.perf_counter() - t
        half = 0.5 * (np.array(sc.highs) - np.array(sc.lows))
        plot_sensitivities(os.path.join(args.out, "sensitivities.png"), list(sc.names),
                           loc, idx, half)  # fmt: skip
        report["sobol"] = {"base_samples": args.sobol, "runs": int(sres.success.size),
                           "seconds": t_sobol, "rows_dropped": idx.dropped,
                           "indices": idx.as_dict()}  # fmt: skip
        report["local"] = {"mode": loc.mode, "seconds_incl_compile": t_loc,
                           "names": list(sc.names), "quantities": qs,
                           "jacobian": loc.jacobian.tolist()}  # fmt: skip
        print(
            f"Sobol: {sres.success.size} runs in {t_sobol:.1f} s; local Jacobian "
            f"({loc.mode} mode) {t_loc:.1f} s incl. compile"
        )
        for a, q in enumerate(qs):
            print(f"  {q}: " + ", ".join(
                f"{n} S1 {idx.S1[a, i]:.2f} ST {idx.ST[a, i]:.2f}"
                for i, n in enumerate(sc.names)))  # fmt: skip
    kj.atomic_write_text(os.path.join(args.out, "report.json"),
                         json.dumps(report, indent=2, default=float) + "\n")  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
