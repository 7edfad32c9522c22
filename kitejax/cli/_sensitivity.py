"""`kitejax sensitivity FILE --out DIR [--samples N] [--seed S]`.

Reads the `[sensitivity]` table (see `kitejax.config._sensitivity`) and writes to `DIR`
(atomically):

- `sensitivity.json`: the local derivatives `d q / d theta` at the nominal point (and
  scaled by half of each range), the tornado swings (each input at its range ends,
  the others nominal), and the Sobol first-order / total indices with 95 % bootstrap
  half-widths over the ranges (uniform, independent);
- `tornado.png`: per quantity, the one-at-a-time swings as bars, with the linear
  prediction of the local derivatives as markers;
- `sobol.png`: per quantity, S1 and ST as bars with their intervals.

Exit code 0, or 2 for bad input.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from .._atomic import atomic_savefig, atomic_write_text, check_not_input
from .._stages import stage
from ..analysis._sampling import Uniform, Variable
from ..analysis._sensitivity import local_sensitivities, tornado
from ..analysis._sobol import sobol_montecarlo
from ..config._sensitivity import load_sensitivity

__all__ = ["sensitivity_command"]


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _local_block(cfg, case) -> dict:
    loc = local_sensitivities(case.system, case.y0, 0.0, case.t1, cfg.names,
                              quantities=cfg.quantities, controls=case.controls,
                              **case.simulate_kwargs())  # fmt: skip
    half = 0.5 * (np.array(cfg.highs) - np.array(cfg.lows))
    scaled = loc.scaled(half)
    return {
        "mode": loc.mode,
        "success": bool(loc.success),
        "nominal": dict(zip(cfg.names, map(float, loc.values), strict=True)),
        "quantities": {q: _finite_or_none(v) for q, v in zip(cfg.quantities, loc.q,
                                                               strict=True)},
        "derivatives": {q: {n: _finite_or_none(loc.jacobian[a, j])
                            for j, n in enumerate(cfg.names)}
                        for a, q in enumerate(cfg.quantities)},
        "scaled_by_half_range": {q: {n: _finite_or_none(scaled[a, j])
                                     for j, n in enumerate(cfg.names)}
                                 for a, q in enumerate(cfg.quantities)},
    }  # fmt: skip


def _tornado_block(cfg, case, progress) -> dict:
    t = tornado(case.system, case.y0, 0.0, case.t1, cfg.names, cfg.lows, cfg.highs,
                controls=case.controls, chunk_size=cfg.chunk_size, progress=progress,
                **case.simulate_kwargs())  # fmt: skip
    return {
        "lows": dict(zip(cfg.names, t["lows"], strict=True)),
        "highs": dict(zip(cfg.names, t["highs"], strict=True)),
        "nominal": {q: _finite_or_none(t["nominal"][q]) for q in cfg.quantities},
        "at_low": {q: dict(zip(cfg.names, map(_finite_or_none, t["low"][q]),
                               strict=True)) for q in cfg.quantities},
        "at_high": {q: dict(zip(cfg.names, map(_finite_or_none, t["high"][q]),
                                strict=True)) for q in cfg.quantities},
    }  # fmt: skip


def _sobol_block(cfg, case, n, seed, progress) -> dict:
    vs = [Variable(nm, Uniform(lo, hi))
          for nm, lo, hi in zip(cfg.names, cfg.lows, cfg.highs, strict=True)]  # fmt: skip
    idx, res = sobol_montecarlo(case.system, case.y0, vs, n, 0.0, case.t1, seed=seed,
                                quantities=cfg.quantities, controls=case.controls,
                                chunk_size=cfg.chunk_size, progress=progress,
                                **case.simulate_kwargs())  # fmt: skip
    d = idx.as_dict()
    clean = {q: {nm: {k: _finite_or_none(v) for k, v in e.items()}
                 for nm, e in per.items()} for q, per in d.items()}  # fmt: skip
    return {"base_samples": n, "runs": int(res.success.size), "failed": res.n_failed,
            "rows_used": idx.n, "rows_dropped": idx.dropped, "seed": seed,
            "indices": clean}  # fmt: skip


def _grid(n):
    cols = min(3, n)
    return -(-n // cols), cols


def plot_tornado(path, cfg, tor: dict, local: dict | None) -> None:
    import matplotlib.pyplot as plt

    rows, cols = _grid(len(cfg.quantities))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 0.5 * len(cfg.names) * rows
                             + 1.6 * rows), squeeze=False)  # fmt: skip
    for ax, q in zip(axes.ravel(), cfg.quantities, strict=False):
        nom = tor["nominal"][q]
        lo = np.array([np.nan if v is None else v for v in tor["at_low"][q].values()])
        hi = np.array([np.nan if v is None else v for v in tor["at_high"][q].values()])
        nom = np.nan if nom is None else nom
        order = np.argsort(-np.nan_to_num(np.abs(hi - lo)))
        y = np.arange(len(cfg.names))
        for yy, j in zip(y, order, strict=True):
            ax.barh(yy, lo[j] - nom, left=nom, color="C0", alpha=0.8,
                    label="at low" if yy == 0 else None)  # fmt: skip
            ax.barh(yy, hi[j] - nom, left=nom, color="C3", alpha=0.8,
                    label="at high" if yy == 0 else None)  # fmt: skip
            if local is not None:
                s = local["scaled_by_half_range"][q][cfg.names[j]]
                if s is not None:
                    ax.plot(
                        [nom - s, nom + s],
                        [yy, yy],
                        "k|",
                        ms=10,
                        label="linear (local derivative)" if yy == 0 else None,
                    )
        ax.axvline(nom, color="k", lw=0.8)
        ax.set_yticks(y, [cfg.names[j] for j in order], fontsize=8)
        ax.invert_yaxis()
        ax.set_title(q, fontsize=9)
        ax.tick_params(axis="x", labelsize=8)
    for ax in axes.ravel()[len(cfg.quantities) :]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7)
    fig.suptitle("one-at-a-time swings over each range (others nominal)", fontsize=10)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def plot_sobol(path, cfg, sob: dict) -> None:
    import matplotlib.pyplot as plt

    rows, cols = _grid(len(cfg.quantities))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.2 * rows), squeeze=False)
    x = np.arange(len(cfg.names))
    for ax, q in zip(axes.ravel(), cfg.quantities, strict=False):
        e = sob["indices"][q]

        def col(key, e=e):
            return np.array([np.nan if e[n][key] is None else e[n][key]
                             for n in cfg.names])  # fmt: skip

        ax.bar(x - 0.2, col("S1"), 0.4, yerr=col("S1_conf"), label="first order S1",
               color="C0", capsize=2)  # fmt: skip
        ax.bar(x + 0.2, col("ST"), 0.4, yerr=col("ST_conf"), label="total ST",
               color="C1", capsize=2)  # fmt: skip
        ax.set_xticks(x, cfg.names, rotation=35, ha="right", fontsize=7)
        ax.set_ylim(-0.05, 1.05)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(q, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    for ax in axes.ravel()[len(cfg.quantities) :]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7)
    fig.suptitle(f"Sobol indices ({sob['rows_used']} base rows, {sob['runs']} runs; "
                 "bars: 95 % bootstrap)", fontsize=10)  # fmt: skip
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def sensitivity_command(args) -> int:
    """Run the CLI verb (see the module notes)."""
    if args.samples is not None and (args.samples < 0 or args.samples == 1):
        raise ValueError(f"--samples must be 0 (no Sobol) or >= 2, got {args.samples}")
    with stage("loading files"):
        cfg = load_sensitivity(args.file)
    case = cfg.case
    n = cfg.samples if args.samples is None else args.samples
    seed = cfg.seed if args.seed is None else args.seed
    files = {k: os.path.join(args.out, k)
             for k in ("sensitivity.json", "tornado.png", "sobol.png")}  # fmt: skip
    check_not_input(files.values(), [args.file, case.doc.path])
    progress = not args.quiet
    out: dict = {"system": case.name, "file": os.path.abspath(cfg.path),
                 "parameters": {n_: [lo, hi] for n_, lo, hi in
                                zip(cfg.names, cfg.lows, cfg.highs, strict=True)},
                 "quantities": list(cfg.quantities)}  # fmt: skip
    if cfg.local:
        with stage("local sensitivities"):
            out["local"] = _local_block(cfg, case)
    if cfg.tornado:
        with stage("tornado"):
            out["tornado"] = _tornado_block(cfg, case, progress)
    if n >= 2:
        with stage("Sobol indices"):
            out["sobol"] = _sobol_block(cfg, case, n, seed, progress)
    _print(out, cfg)  # the result first, then the files
    with stage("writing"):
        atomic_write_text(files["sensitivity.json"],
                          json.dumps(out, indent=2, allow_nan=False) + "\n")  # fmt: skip
    if not args.no_plot:
        with stage("figures"):
            if "tornado" in out:
                plot_tornado(files["tornado.png"], cfg, out["tornado"], out.get("local"))
            if "sobol" in out:
                plot_sobol(files["sobol.png"], cfg, out["sobol"])
    print(f"wrote {args.out}")
    return 0


def _print(out: dict, cfg) -> None:
    for q in cfg.quantities:
        print(f"{q}:")
        for n in cfg.names:
            parts = []
            if "local" in out:
                s = out["local"]["scaled_by_half_range"][q][n]
                parts.append(f"dq (half range) {s:+.4g}" if s is not None else "dq -")
            if "sobol" in out:
                e = out["sobol"]["indices"][q][n]
                if e["S1"] is not None:
                    parts.append(f"S1 {e['S1']:.3f}+-{e['S1_conf']:.3f} "
                                 f"ST {e['ST']:.3f}+-{e['ST_conf']:.3f}")  # fmt: skip
            print(f"  {n:24s} " + ", ".join(parts))
