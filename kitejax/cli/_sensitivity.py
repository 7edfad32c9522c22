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
from .._figures import INPUT_LABEL, quantity_label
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


def plot_tornado(path, cfg, tor: dict, local: dict | None, dimensional=True) -> None:
    import matplotlib.pyplot as plt

    fig = tornado_figure(cfg, tor, local, dimensional)
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def _as_array(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def _tornado_panel(ax, cfg, tor: dict, local: dict | None, q: str, dim: bool) -> None:
    """One quantity's swings: bars from the nominal value to the value at each input's
    low and high end, longest on top; the local derivative's linear prediction as
    markers."""
    nom = tor["nominal"][q]
    nom = np.nan if nom is None else nom
    lo = _as_array(tor["at_low"][q].values())
    hi = _as_array(tor["at_high"][q].values())
    order = np.argsort(-np.nan_to_num(np.abs(hi - lo)))
    y = np.arange(len(cfg.names))
    for yy, j in zip(y, order, strict=True):
        ax.barh(yy, lo[j] - nom, left=nom, color="C0", alpha=0.8,
                label="input at its low end" if yy == 0 else None)  # fmt: skip
        ax.barh(yy, hi[j] - nom, left=nom, color="C3", alpha=0.8,
                label="input at its high end" if yy == 0 else None)  # fmt: skip
        s = None if local is None else local["scaled_by_half_range"][q][cfg.names[j]]
        if s is not None:
            ax.plot([nom - s, nom + s], [yy, yy], "k|", ms=10,
                    label="linear (local derivative)" if yy == 0 else None)  # fmt: skip
    ax.axvline(nom, color="k", lw=0.8, label="nominal")
    ticks = [f"{cfg.names[j]}\n[{cfg.lows[j]:.3g}, {cfg.highs[j]:.3g}]" for j in order]
    ax.set_yticks(y, ticks, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel(quantity_label(q, dim), fontsize=8)
    ax.set_ylabel(INPUT_LABEL, fontsize=8)
    ax.set_title(quantity_label(q, dim).rsplit(" (", 1)[0], fontsize=9)
    ax.tick_params(axis="x", labelsize=8)
    ax.ticklabel_format(axis="x", useOffset=False)  # values as they are, no "+1"


def tornado_figure(cfg, tor: dict, local: dict | None, dimensional: bool = True):
    """Per quantity, the one-at-a-time swings (see [`plot_tornado`][])."""
    import matplotlib.pyplot as plt

    rows, cols = _grid(len(cfg.quantities))
    fig, axes = plt.subplots(rows, cols, figsize=(4.8 * cols, 0.6 * len(cfg.names) * rows
                             + 1.8 * rows), squeeze=False)  # fmt: skip
    for ax, q in zip(axes.ravel(), cfg.quantities, strict=False):
        _tornado_panel(ax, cfg, tor, local, q, dimensional)
    for ax in axes.ravel()[len(cfg.quantities) :]:
        ax.axis("off")
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7)
    fig.suptitle("one-at-a-time swings over each input's range [low, high] (others "
                 "nominal)", fontsize=10)  # fmt: skip
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return fig


def plot_sobol(path, cfg, sob: dict, dimensional: bool = True) -> None:
    import matplotlib.pyplot as plt

    fig = sobol_figure(cfg, sob, dimensional)
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def _sobol_panel(ax, cfg, e: dict, q: str, dim: bool) -> None:
    """One quantity's first-order and total indices with their 95 % intervals; the y
    axis spans [0, 1] and every interval, whatever lies outside [0, 1]."""
    x = np.arange(len(cfg.names))

    def col(key):
        return _as_array(e[n][key] for n in cfg.names)

    s1, c1, st, ct = col("S1"), col("S1_conf"), col("ST"), col("ST_conf")
    ax.bar(x - 0.2, s1, 0.4, yerr=c1, label="first order S1", color="C0", capsize=2)
    ax.bar(x + 0.2, st, 0.4, yerr=ct, label="total ST", color="C1", capsize=2)
    ax.set_xticks(x, cfg.names, rotation=35, ha="right", fontsize=7)
    ends = np.concatenate([s1 - c1, s1 + c1, st - ct, st + ct, [0.0, 1.0]])
    ends = ends[np.isfinite(ends)]
    pad = 0.05 * (ends.max() - ends.min())
    ax.set_ylim(ends.min() - pad, ends.max() + pad)
    ax.axhline(0, color="k", lw=0.6)
    ax.axhline(1, color="0.5", lw=0.6, ls=":")
    ax.set_xlabel(INPUT_LABEL, fontsize=8)
    ax.set_ylabel("Sobol index (-)", fontsize=8)
    ax.set_title(quantity_label(q, dim), fontsize=9)
    ax.grid(axis="y", alpha=0.3)


def sobol_figure(cfg, sob: dict, dimensional: bool = True):
    """Per quantity, S1 and ST with their intervals (see [`plot_sobol`][])."""
    import matplotlib.pyplot as plt

    rows, cols = _grid(len(cfg.quantities))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), squeeze=False)
    for ax, q in zip(axes.ravel(), cfg.quantities, strict=False):
        _sobol_panel(ax, cfg, sob["indices"][q], q, dimensional)
    for ax in axes.ravel()[len(cfg.quantities) :]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7)
    fig.suptitle(f"Sobol indices of each quantity ({sob['rows_used']} base rows, "
                 f"{sob['runs']} runs; error bars: 95 % bootstrap intervals)",
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    return fig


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
        dim = getattr(case.system, "is_dimensional", True)
        with stage("figures"):
            if "tornado" in out:
                plot_tornado(files["tornado.png"], cfg, out["tornado"], out.get("local"),
                             dim)  # fmt: skip
            if "sobol" in out:
                plot_sobol(files["sobol.png"], cfg, out["sobol"], dim)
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
