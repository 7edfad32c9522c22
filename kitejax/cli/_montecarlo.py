"""`kitejax montecarlo FILE --samples N --out DIR [--seed S] [--chunk-size C]`.

`FILE` is a system file with a `[montecarlo]` table or a Monte Carlo file naming its
system file (see `kitejax.config._montecarlo`). Writes to `DIR` (atomically):

- `members.csv`: one row per member: index, success, impacted, the sampled values and
  the quantities of interest (empty cells where a member has none: failed, or not on
  the ground at `t1`);
- `summary.json`: counts (members, failed, landed), statistics of every variable and
  quantity, and the landing footprint (covariance ellipses, downrange / crossrange
  percentiles, miss distance);
- `footprint.png` (systems with a ground): the landing points with their 1/2/3-sigma
  ellipses, the CEP circle and the wind; `histograms.png`: the quantities of interest.

A short table goes to stdout, the progress bar to stderr (`--quiet`: none).
Exit code 0, or 2 for bad input (the message names the file, line and key).
"""

from __future__ import annotations

import io
import json
import math
import os

import numpy as np

from .._atomic import atomic_savefig, atomic_write_text, check_not_input
from .._stages import stage
from ..analysis._montecarlo import (
    MonteCarloResult,
    run_montecarlo,
    summarise_montecarlo,
)
from ..analysis._sampling import sample_design
from ..config._montecarlo import load_montecarlo

__all__ = ["montecarlo_command", "write_members_csv"]


def _cell(x) -> str:
    if isinstance(x, bool | np.bool_):
        return "1" if x else "0"
    x = float(x)
    return repr(x) if math.isfinite(x) else ""


def write_members_csv(path: str, result: MonteCarloResult) -> None:
    """The per-member table (CSV, empty cells for missing values)."""
    d = result.design
    qn = list(result.quantities)
    buf = io.StringIO()
    buf.write(",".join(["member", "success", "impacted", *d.names, *qn]) + "\n")
    for b in range(d.values.shape[0]):
        row = [str(b), _cell(result.success[b]), _cell(result.impacted[b])]
        row += [_cell(v) for v in d.values[b]]
        row += [_cell(result.quantities[k][b]) if result.usable(k)[b] else "" for k in qn]
        buf.write(",".join(row) + "\n")
    atomic_write_text(path, buf.getvalue())


def _ellipse_xy(center, e, n=200):
    t = np.linspace(0.0, 2 * np.pi, n)
    a, b = e["semi_axes"]
    phi = math.radians(e["angle_deg"])  # from north (x_N) towards east (y_E)
    xn = a * np.cos(t) * math.cos(phi) - b * np.sin(t) * math.sin(phi)
    ye = a * np.cos(t) * math.sin(phi) + b * np.sin(t) * math.cos(phi)
    return center[1] + ye, center[0] + xn  # plot east right, north up


def plot_footprint(
    path: str, result: MonteCarloResult, summary: dict, wind: list | None = None
) -> None:
    """`footprint.png`: landing points, release, covariance ellipses, the CEP circle
    and the wind (`wind`: `[(height m, W_north, W_east)]` of the system's wind, see
    [`wind_arrows`][])."""
    import matplotlib.pyplot as plt

    fig = footprint_figure(result, summary, wind)
    atomic_savefig(fig, path, dpi=130)
    plt.close(fig)


def _cep_circle(ax, summary: dict) -> None:
    """The CEP (50 %) circle: about the mean landing point, radius the median miss
    distance."""
    fp = summary["footprint"]
    miss = fp.get("miss_distance") or {}
    ell = fp.get("ellipses")
    if not miss.get("percentiles") or ell is None:
        return
    r = miss["percentiles"]["p50"]
    c = ell["center"]
    a = np.linspace(0.0, 2 * np.pi, 200)
    ax.plot(c[1] + r * np.sin(a), c[0] + r * np.cos(a), "k--", lw=1.0,
            label=f"CEP (50 % within) {r:.3g} m")  # fmt: skip


def _wind_arrow(ax, wind: list | None) -> None:
    """An arrow in the upper-left corner along the wind (the direction it blows to)
    at the highest height given, with its from-direction and speed at each height."""
    if not wind:
        return
    lines = []
    for h, wn, we in wind:
        speed = math.hypot(wn, we)
        frm = math.degrees(math.atan2(-we, -wn)) % 360.0
        lines.append(f"{speed:.1f} m/s from {frm:.0f} deg at {h:.0f} m")
    h, wn, we = wind[-1]
    speed = math.hypot(wn, we)
    if speed > 0:
        ue, un = we / speed, wn / speed
        ax.annotate("", xy=(0.1, 0.9), xycoords="axes fraction",
                    xytext=(-28 * ue, -28 * un), textcoords="offset points",
                    arrowprops=dict(arrowstyle="-|>", color="C0", lw=2))  # fmt: skip
    ax.text(0.03, 0.84, "nominal wind: " + "\n".join(lines) if speed > 0 else "no wind",
            transform=ax.transAxes, fontsize=7, va="top", color="C0")  # fmt: skip


def footprint_figure(result: MonteCarloResult, summary: dict, wind: list | None = None):
    """The landing footprint figure (see [`plot_footprint`][])."""
    import matplotlib.pyplot as plt

    q = result.quantities
    ok = result.usable("landing_x_N")
    fig, ax = plt.subplots(figsize=(6.5, 7.5))
    ax.plot(q["landing_y_E"][ok], q["landing_x_N"][ok], ".", ms=3, alpha=0.5,
            label=f"landing points ({int(ok.sum())})")  # fmt: skip
    r = result.release_point
    ax.plot([r[1]], [r[0]], "k^", label="release")
    ell = summary["footprint"]["ellipses"]
    if ell is not None:
        for e, c in zip(ell["ellipses"], ("C1", "C2", "C3"), strict=False):
            x, y = _ellipse_xy(ell["center"], e)
            ax.plot(x, y, c, label=f"{e['k']:g}-sigma ellipse (holds "
                    f"{100 * e['fraction_inside']:.1f} %, Gaussian "
                    f"{100 * e['probability']:.1f} %)")  # fmt: skip
        ax.plot([ell["center"][1]], [ell["center"][0]], "k+", ms=12, label="mean")
    _cep_circle(ax, summary)
    _wind_arrow(ax, wind)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    failed = summary["failed"]
    ax.set_title(f"landing footprint: {summary['members']} members, {failed} failed, "
                 f"{summary.get('not_landed', 0)} not landed", fontsize=9)  # fmt: skip
    fig.tight_layout()
    return fig


def wind_arrows(case) -> list | None:
    """`[(height, W_north, W_east)]` of the case's wind near the ground (10 m) and at
    the start height, for the footprint figure; None without a wind."""
    wind = getattr(case.system, "wind", None)
    if wind is None or type(wind).__name__ == "NoWind":
        return None
    heights = [10.0]
    try:
        h0 = float(case.system.outputs(0.0, case.y0, case.controls)["altitude"])
        if math.isfinite(h0) and h0 > 10.0:
            heights.append(h0)
    except (KeyError, TypeError, ValueError):
        pass
    return [(h, *map(float, np.asarray(wind.velocity(h))[:2])) for h in heights]


def plot_histograms(
    path: str, result: MonteCarloResult, dimensional: bool = True
) -> None:
    import matplotlib.pyplot as plt

    fig = histograms_figure(result, dimensional)
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def histograms_figure(result: MonteCarloResult, dimensional: bool = True):
    """One histogram per quantity of interest, with its median and 5 / 95 %."""
    import matplotlib.pyplot as plt

    from .._figures import quantity_label

    names = list(result.quantities)
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.7 * cols, 2.9 * rows), squeeze=False)
    for ax, k in zip(axes.ravel(), names, strict=False):
        x = result.quantities[k][result.usable(k)]
        if x.size:
            ax.hist(x, bins=max(10, min(60, int(np.sqrt(x.size)))), color="C0")
            for p, ls in ((5, ":"), (50, "--"), (95, ":")):
                ax.axvline(np.percentile(x, p), color="k", ls=ls, lw=0.8)
        label = quantity_label(k, dimensional)
        ax.set_title(f"{label.rsplit(' (', 1)[0]} (n = {x.size})", fontsize=9)
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("members (count)", fontsize=8)
        ax.tick_params(labelsize=8)
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    fig.suptitle("quantities of interest (dashed: median, dotted: 5 / 95 %)", fontsize=10)
    fig.tight_layout()
    return fig


def _print_table(summary: dict) -> None:
    print(f"members {summary['members']}, succeeded {summary['succeeded']}, failed "
          f"{summary['failed']}" + (f", landed {summary['landed']}, not landed "
          f"{summary['not_landed']}" if "landed" in summary else ""))  # fmt: skip
    print(f"  {'quantity':24s} {'mean':>12s} {'std':>11s} {'p5':>12s} {'p95':>12s}")
    rows = dict(summary["quantities"])
    fp = summary.get("footprint", {})
    for k in ("downrange", "crossrange", "miss_distance"):
        if k in fp:
            rows[k] = fp[k]
    for k, v in rows.items():
        if v["count"] == 0:
            print(f"  {k:24s} (no members)")
            continue
        p = v["percentiles"]
        print(f"  {k:24s} {v['mean']:12.5g} {v['std']:11.4g} {p['p5']:12.5g} "
              f"{p['p95']:12.5g}")  # fmt: skip


def montecarlo_command(args) -> int:
    """Run the CLI verb (see the module notes)."""
    if args.samples is not None and args.samples <= 0:
        raise ValueError(f"--samples must be a positive integer, got {args.samples}")
    if args.chunk_size is not None and args.chunk_size <= 0:
        raise ValueError(f"--chunk-size must be a positive integer, got "
                         f"{args.chunk_size}")  # fmt: skip
    with stage("loading files"):
        cfg = load_montecarlo(args.file)
    n = cfg.samples if args.samples is None else args.samples
    seed = cfg.seed if args.seed is None else args.seed
    chunk = cfg.chunk_size if args.chunk_size is None else args.chunk_size
    out = args.out
    files = {k: os.path.join(out, k) for k in ("members.csv", "summary.json",
             "footprint.png", "histograms.png")}  # fmt: skip
    check_not_input(files.values(), [args.file, cfg.case.doc.path])
    design = sample_design(cfg.variables, n, seed, cfg.correlations)
    case = cfg.case
    with stage("simulating the members"):
        res = run_montecarlo(case.system, case.y0, design, 0.0, case.t1,
                             controls=case.controls, chunk_size=chunk,
                             progress=not args.quiet,
                             **case.simulate_kwargs())  # fmt: skip
        summary = summarise_montecarlo(res)
    summary = {"system": case.name, "file": os.path.abspath(cfg.path),
               "t1": case.t1, **summary}  # fmt: skip
    _print_table(summary)  # the result first, then the files
    with stage("writing"):
        write_members_csv(files["members.csv"], res)
        text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
        atomic_write_text(files["summary.json"], text)
    if not args.no_plot:
        with stage("figures"):
            if summary.get("footprint", {}).get("points", 0) > 0:
                plot_footprint(files["footprint.png"], res, summary, wind_arrows(case))
            plot_histograms(files["histograms.png"], res,
                            getattr(case.system, "is_dimensional", True))  # fmt: skip
    print(f"wrote {out}")
    return 0
