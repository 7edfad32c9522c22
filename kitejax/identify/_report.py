"""Fit reports: `fit.json`, a terminal parameter table and figures.

Per-channel fit metrics (each component separately, over the samples present):

- RMS of the residual `e = z - y`;
- coefficient of determination `R^2 = 1 - sum e^2 / sum (z - mean z)^2`;
- Theil inequality coefficient `TIC = RMS(e) / (sqrt(mean z^2) + sqrt(mean y^2))`
  (0 = perfect, 1 = no agreement; below ~0.3 is usually called a good match).

`fit.json` also holds the model-adequacy table and verdict (`"adequacy"`, `"misfit"`,
`"verdict"`; see `kitejax.identify._adequacy`): the residual RMS of every channel
component against its *stated* noise, R^2, Theil's coefficient, the whiteness of the
residuals, and which channels the model does not explain.

Everything is written atomically (`kitejax._atomic`), and an output may never be one of
the inputs.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from .._atomic import atomic_savefig, atomic_write_text, check_not_input
from .._figures import (
    PARAMETER_LABEL,
    TIME_LABEL,
    UNITLESS,
    axis_label,
    channel_display,
    controls_panel,
    record_title,
    shade_span,
)
from ._adequacy import adequacy, format_adequacy
from ._fitted import fitted_values
from ._uncertainty import autocorrelation

__all__ = ["channel_metrics", "fit_summary", "format_table", "write_report"]


def channel_metrics(z: np.ndarray, y: np.ndarray, residual: np.ndarray | None = None):
    """RMS, R^2 and TIC per component of one channel (NaN samples ignored).

    **Arguments:** `z` measured (N, d), `y` predicted (N, d), optional `residual`
    (N, d) when it is not simply `z - y` (wrapped angles).

    **Returns:** a list of dicts (one per component) with `n`, `rms`, `r2`, `tic`.
    """
    z = np.asarray(z, float)
    y = np.asarray(y, float)
    e = z - y if residual is None else np.asarray(residual, float)
    out = []
    for j in range(z.shape[1]):
        ok = np.isfinite(z[:, j]) & np.isfinite(e[:, j]) & np.isfinite(y[:, j])
        zj, yj, ej = z[ok, j], y[ok, j], e[ok, j]
        n = int(ok.sum())
        if n == 0:
            out.append(dict(n=0, rms=math.nan, r2=math.nan, tic=math.nan))
            continue
        rms = float(np.sqrt(np.mean(ej**2)))
        ss = float(np.sum((zj - zj.mean()) ** 2))
        r2 = 1.0 - float(np.sum(ej**2)) / ss if ss > 0 else math.nan
        den = float(np.sqrt(np.mean(zj**2)) + np.sqrt(np.mean(yj**2)))
        tic = rms / den if den > 0 else math.nan
        out.append(dict(n=n, rms=rms, r2=r2, tic=tic))
    return out


def _f(x):
    """JSON-safe float."""
    x = float(x)
    return x if math.isfinite(x) else None


def fit_summary(result, *, inputs: dict | None = None) -> dict:
    """The content of `fit.json` as a plain dict."""
    u = result.uncertainty
    adq = _adequacy_of(result)
    out = dict(
        status=result.status,
        verdict="misfit" if result.converged and adq.misfit else result.status,
        misfit=adq.misfit,
        message=result.message,
        converged=result.converged,
        cost=_f(result.cost),
        gradient_cosine=_f(result.gradient_cosine),
        iterations=result.n_iterations,
        model_evaluations=result.n_evaluations,
        wall_time_s=_f(result.wall_time),
        system=type(result.system).__name__,
        records=[
            dict(source=r.log.source, y0=[_f(v) for v in result.y0s[k]])
            for k, r in enumerate(result.records)
        ],
        parameters=_parameter_rows(result),
        fixed_parameters=list(getattr(result, "fixed", [])),
        warnings=list(result.warnings),
        channels=_channel_rows(result),
        adequacy=_jsonable_tree(adq.as_dict()),
        convergence_log=[{k: _jsonable(v) for k, v in h.items()} for h in result.history],
    )
    if u is not None:
        out["correlation"] = dict(
            names=u.names,
            matrix=[[_f(x) for x in row] for row in u.correlation],
            flagged=[dict(a=a, b=b, r=_f(r)) for a, b, r in u.high_correlations],
        )
        out["identifiability"] = _identifiability(u)
    if inputs:
        out["inputs"] = {k: os.fspath(v) for k, v in inputs.items() if v is not None}
    # Every fitted number (all system parameters, per record t0, y0, calibration), so
    # that `kitejax predict` rebuilds the fitted model whatever the free names were.
    out["fitted"] = fitted_values(result)
    return out


def _adequacy_of(result):
    """The fit's adequacy table (computed here for a result that has none, e.g. one
    pickled by an older kitejax)."""
    adq = getattr(result, "adequacy", None)
    return adq if adq is not None else adequacy(result)


def _jsonable_tree(x):
    """JSON-safe copy of nested dicts/lists/tuples (non-finite floats as null)."""
    if isinstance(x, dict):
        return {k: _jsonable_tree(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable_tree(v) for v in x]
    return _jsonable(x)


def _parameter_rows(result) -> list[dict]:
    """fit.json `parameters`: value, start, standard errors and extras of each
    physical free parameter."""
    u = result.uncertainty
    params = []
    for i in range(result.n_physical):
        d = dict(
            name=result.names[i],
            kind=result.kinds[i],
            value=_f(result.values[i]),
            start=_f(result.start[i]),
        )
        if u is not None:
            d.update(
                std=_f(u.std[i]),
                std_coloured=_f(u.std_coloured[i]),
                ci95=[_f(u.ci95[i, 0]), _f(u.ci95[i, 1])],
            )
        d.update(_extras(result, i))
        params.append(d)
    return params


def _channel_rows(result) -> list[dict]:
    """fit.json `channels`: per record, channel and component the noise level and
    the fit metrics (RMS, R^2, Theil's inequality coefficient)."""
    channels = []
    for k, rec in enumerate(result.records):
        for c in result.channel_names[k]:
            ch = rec.log[c]
            mets = channel_metrics(
                ch.values, result.predictions[k][c], result.residuals[k][c]
            )
            channels.extend(
                dict(
                    record=k,
                    channel=c,
                    kind=ch.kind,
                    component=ch.components[j],
                    unit=ch.units[j],
                    n=mt["n"],
                    sigma=_f(result.sigma[k][c][j]),
                    rms=_f(mt["rms"]),
                    r2=_f(mt["r2"]),
                    tic=_f(mt["tic"]),
                )
                for j, mt in enumerate(mets)
            )
    return channels


def _identifiability(u) -> dict:
    """fit.json `identifiability`: conditioning, null directions, warnings and the
    weakest combinations of the system parameters, named (relative changes; see
    kitejax.identify._uncertainty.weak_combinations)."""
    return dict(
        condition_number=_f(u.condition_number),
        singular_values=[_f(s) for s in u.singular_values],
        null_directions=[
            [dict(name=n, coefficient=_f(c)) for n, c in d] for d in u.null_directions
        ],
        warnings=list(u.warnings),
        coloured_lag_windows=dict(u.lags),
        combinations=[
            dict(
                relative_std=_f(c["relative_std"]),
                identifiable=c["identifiable"],
                terms=[
                    dict(name=n, coefficient=_f(co), scale=_f(sc))
                    for n, co, sc in c["terms"]
                ],
            )
            for c in getattr(u, "combinations", [])
        ],
    )


def _extras(result, i: int) -> dict:
    """fit.json extras of parameter `i`: its tie, a bound it sits on, and the
    initial-attitude angles in degrees."""
    out = {}
    name = result.names[i]
    if name in result.ties:
        out["tie"] = result.ties[name]
    if result.on_bound and result.on_bound[i] is not None:
        out["on_bound"] = result.on_bound[i]
    if result.kinds[i] == "attitude":
        out["value_deg"] = _f(math.degrees(result.values[i]))
        if result.uncertainty is not None:
            out["std_deg"] = _f(math.degrees(result.uncertainty.std[i]))
    return out


def _jsonable(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return _f(v)
    return v


def format_table(result) -> str:
    """The parameter table printed by `kitejax fit`."""
    u = result.uncertainty
    m = result.n_physical
    w = max(
        10,
        max(
            len(n) + 4 * (k == "attitude")
            for n, k in zip(result.names[:m], result.kinds, strict=False)
        ),
    )
    head = (
        f"{'parameter':<{w}}  {'estimate':>13}  {'std err':>11}  {'std (col.)':>11}  "
        f"{'95% interval':>27}  {'start':>11}"
    )
    lines = [head, "-" * len(head)]
    for i in range(m):
        # initial-attitude angles in degrees (small-angle interpretable)
        f = 180.0 / math.pi if result.kinds[i] == "attitude" else 1.0
        name = result.names[i] + (" deg" if f != 1.0 else "")
        v, start = f * result.values[i], f * result.start[i]
        mark = ""
        if result.on_bound and result.on_bound[i] is not None:
            mark = f"  (on {result.on_bound[i]} bound)"
        if u is not None:
            s, sc = f * u.std[i], f * u.std_coloured[i]
            lo, hi = f * u.ci95[i]
            lines.append(
                f"{name:<{w}}  {v:>13.6g}  {s:>11.3g}  {sc:>11.3g}  "
                f"[{lo:>11.5g}, {hi:>11.5g}]  {start:>11.5g}{mark}"
            )
        else:
            lines.append(f"{name:<{w}}  {v:>13.6g}  {start:>11.5g}{mark}")
    for t in result.ties.values():
        lines.append(f"tie: {t}")
    fixed = list(getattr(result, "fixed", []))
    if fixed:
        shown = ", ".join(fixed[:8]) + (
            f", ... ({len(fixed) - 8} more)" if len(fixed) > 8 else ""
        )
        lines.append(
            f"held at their given values, so not in the standard errors: "
            f"{len(fixed)} system parameter{'s' * (len(fixed) != 1)} ({shown}; "
            f"all in fit.json)"
        )
    adq = _adequacy_of(result)
    lines += ["", format_adequacy(adq), ""]
    lines.append(
        f"status: {result.status} ({result.message}); {result.n_iterations} iterations, "
        f"{result.n_evaluations} model evaluations, {result.wall_time:.1f} s"
    )
    if u is not None:
        lines.append(f"condition number (column-scaled): {u.condition_number:.3g}")
        for wmsg in u.warnings:
            lines.append(f"warning: {wmsg}")
    for wmsg in result.warnings:
        if wmsg != adq.summary:  # the verdict has its own line below
            lines.append(f"warning: {wmsg}")
    if adq.misfit:
        lines.append(f"misfit: {result.status}, but {adq.summary}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------


def _series(result, k):
    """(title, ylabel, t, z, y, e, e_white) per channel component of record k, in the
    units shown (radians in degrees, position down as altitude); `e_white` is the
    residual as the fit weighs it (whitened where the channel states a Gauss-Markov
    noise part), or None (it is unitless)."""
    out = []
    rec = result.records[k]
    wr = result.extra.get("weighted_residual")
    rows = {(kk, c): (off, N, d) for kk, c, off, N, d in result.residual_layout}
    for c in result.channel_names[k]:
        ch = rec.log[c]
        y = result.predictions[k][c]
        e = result.residuals[k][c]
        ew = None
        if wr is not None and getattr(ch, "markov_sigma", None) is not None:
            off, N, d = rows[(k, c)]
            ew = np.where(
                ch.valid, np.asarray(wr)[off : off + N * d].reshape(N, d), np.nan
            )
        for j in range(ch.dim):
            title, ylab, f = channel_display(c, ch.kind, ch.components[j], ch.units[j])
            out.append(
                (title, ylab, ch.t, f * ch.values[:, j], f * y[:, j], f * e[:, j],
                 None if ew is None else ew[:, j])
            )  # fmt: skip
    return out


def _grid(n):
    cols = min(3, n)
    rows = int(math.ceil(n / cols))
    return rows, cols


def _record_controls(rec):
    """(t, delta, deltaDelta) of a record's logged controls (a `control` channel of
    its log, else its control schedule), or None when it has none."""
    for ch in rec.log:
        if ch.kind == "control":
            return ch.t, ch.values[:, 0], ch.values[:, 1]
    ctl = rec.controls
    if ctl is None or type(ctl).__name__ == "NoControl":
        return None
    import jax

    t = np.linspace(*rec.log.span(), 400)
    u = np.asarray(jax.vmap(ctl)(t))
    return t, u[:, 0], u[:, 1]


def _autocorr_panel(ax, t, e, ew, title):
    """Normalised autocorrelation of one residual series with its white-noise band."""
    if ew is not None:  # GLS channel: the whitened residual is the white one
        e = ew
        title = title + " (whitened)"
    ok = np.isfinite(e)
    ee = np.where(ok, e, 0.0)
    n = int(ok.sum())
    maxlag = max(2, min(len(ee) - 1, len(ee) // 5))
    ac = autocorrelation(ee, maxlag)
    ac = ac / ac[0] if ac[0] > 0 else ac
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    ax.plot(np.arange(maxlag + 1) * dt, ac, "-", lw=1.0, color="C2")
    band = 2.0 / math.sqrt(max(n, 1))
    ax.axhspan(-band, band, color="0.85")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel(axis_label("lag", "s"), fontsize=7)
    ax.set_ylabel(axis_label("autocorrelation", UNITLESS), fontsize=7)
    return title


_SERIES_TITLES = dict(
    fit="measured vs simulated",
    residuals="residuals (measured - simulated)",
    autocorr="residual autocorrelation (grey: white-noise 95% band)",
)


def _figure_series(result, k, what: str, span=None):
    """One record's channels: measured vs simulated (`what="fit"`), residuals or
    residual autocorrelation, one panel per component; the held-out `span` shaded;
    a controls panel under the time series when the record has logged controls."""
    import matplotlib.pyplot as plt

    ser = _series(result, k)
    rows, cols = _grid(len(ser))
    ctl = None if what == "autocorr" else _record_controls(result.records[k])
    extra = 0 if ctl is None else 1
    fig = plt.figure(figsize=(4.2 * cols, 2.4 * (rows + extra) + 0.3))
    gs = fig.add_gridspec(rows + extra, cols)
    axes = [fig.add_subplot(gs[i // cols, i % cols]) for i in range(len(ser))]
    for ax, (title, ylab, t, z, y, e, ew) in zip(axes, ser, strict=True):
        if what == "fit":
            ax.plot(t, z, ".", ms=1.5, color="0.55", label="measured")
            ax.plot(t, y, "-", lw=1.0, color="C0", label="simulated")
        elif what == "residuals":
            ax.plot(t, e, ".", ms=1.5, color="C3")
            ax.axhline(0.0, color="k", lw=0.6)
        else:
            title = _autocorr_panel(ax, t, e, ew, title)
        if what != "autocorr":
            shade_span(ax, span)
            ax.set_xlabel(TIME_LABEL, fontsize=7)
            ax.set_ylabel(ylab, fontsize=7)
        ax.set_title(title, fontsize=8)
        ax.tick_params(labelsize=7)
    if ctl is not None:
        cax = fig.add_subplot(gs[rows, :])
        controls_panel(cax, *ctl)
        shade_span(cax, span, label=None)
    if what == "fit" or (what == "residuals" and span is not None):
        axes[0].legend(fontsize=7)
    name = record_title(result.records[k].log.source, k, len(result.records))
    fig.suptitle(f"{name}: {_SERIES_TITLES[what]}", fontsize=10)
    fig.tight_layout()
    return fig


def _figure_correlation(result):
    import matplotlib.pyplot as plt

    u = result.uncertainty
    m = len(u.names)
    size = max(4.0, 0.38 * m + 2.0)
    fig, ax = plt.subplots(figsize=(size + 1.0, size))
    im = ax.imshow(u.correlation, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(m), u.names, rotation=90, fontsize=7)
    ax.set_yticks(range(m), u.names, fontsize=7)
    ax.set_xlabel(PARAMETER_LABEL)
    ax.set_ylabel(PARAMETER_LABEL)
    if m <= 25:
        for i in range(m):
            for j in range(m):
                r = u.correlation[i, j]
                strong = abs(r) > 0.9 and i != j
                ax.text(j, i, f"{r:.2f}", ha="center", va="center", fontsize=5,
                        color="w" if abs(r) > 0.6 else "k",
                        fontweight="bold" if strong else "normal")  # fmt: skip
    cb = fig.colorbar(im, ax=ax, fraction=0.046)
    cb.set_label(axis_label("correlation r", UNITLESS))
    ax.set_title(
        "parameter correlation (red +1, blue -1; |r| > 0.9 off the diagonal in bold)",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


def write_report(
    result,
    out_dir: str | os.PathLike,
    *,
    inputs: dict | None = None,
    plots: bool = True,
    validate_span: tuple[float, float] | None = None,
) -> dict[str, str]:
    """Write `fit.json` (and the figures) into `out_dir`.

    **Arguments:**

    - `result`: a [`FitResult`][kitejax.FitResult].
    - `out_dir`: output folder (created).
    - `inputs`: mapping label -> input path (recorded in fit.json, and never
      overwritten).
    - `plots`: write the PNG figures.
    - `validate_span`: `(t0, t1)` of a span held out of the fit (`--validate`),
      shaded on the figures.

    **Returns:** mapping label -> path of every file written.
    """
    out_dir = os.fspath(out_dir)
    paths = {"fit.json": os.path.join(out_dir, "fit.json")}
    if plots:
        for k in range(len(result.records)):
            sfx = "" if len(result.records) == 1 else f"_record{k}"
            for what in ("fit", "residuals", "autocorr"):
                paths[f"{what}{sfx}"] = os.path.join(out_dir, f"{what}{sfx}.png")
        if result.uncertainty is not None:
            paths["correlation"] = os.path.join(out_dir, "correlation.png")
    in_paths = [v for v in (inputs or {}).values() if v is not None]
    check_not_input(paths.values(), [os.fspath(p) for p in in_paths])
    summary = fit_summary(result, inputs=inputs)
    atomic_write_text(paths["fit.json"], json.dumps(summary, indent=1) + "\n")
    if plots:
        import matplotlib.pyplot as plt

        for k in range(len(result.records)):
            sfx = "" if len(result.records) == 1 else f"_record{k}"
            for what in ("fit", "residuals", "autocorr"):
                fig = _figure_series(result, k, what, validate_span)
                atomic_savefig(fig, paths[f"{what}{sfx}"], dpi=110)
                plt.close(fig)
        if result.uncertainty is not None:
            fig = _figure_correlation(result)
            atomic_savefig(fig, paths["correlation"], dpi=110)
            plt.close(fig)
    return paths
