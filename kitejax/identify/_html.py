"""The HTML fit report: one self-contained file built from a fit's output folder.

[`write_html_report`][] reads what `kitejax fit` wrote into its folder (`fit.json`,
`recovery.json`, `validation*.json`, `descent.json` and the PNG figures) and writes
`report.html` beside them: the verdict and convergence (iterations, cost history,
status), the parameter table (estimate, standard errors, 95 % interval, unit, start,
recovery against the truth when one is known), the parameters held fixed, the
identifiability warnings and correlations, the per-channel adequacy statistics, the
figures (embedded as base64 PNG) and the command line that made the fit. The page
loads nothing from the network: it reads the same offline.

Units come from the system file the fit names (`kitejax.systems._parameter_info`)
and from the channels' units in `fit.json`; a unit that cannot be found is left
blank.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

from .._atomic import MANIFEST, atomic_write_text

__all__ = ["REPORT_NAME", "html_report", "write_html_report"]

REPORT_NAME = "report.html"

# Known figures, in the order the report shows them, with their captions.
_FIGURES = (
    ("fit", "Measured and simulated channels"),
    ("residuals", "Residuals: measured minus simulated"),
    ("autocorr", "Residual autocorrelation against the white-noise band"),
    ("correlation", "Correlation of the estimates"),
    ("validation", "Held-out span: measured and predicted"),
    ("descent", "Descent: the record and the fitted phases"),
)

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2em auto;
max-width:1200px;padding:0 1em;color:#1d2329;line-height:1.4}
h1{font-size:1.6em;margin-bottom:.2em}h2{margin-top:1.6em;border-bottom:1px solid #ccd;
padding-bottom:.2em}table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #d5d8dc;padding:.25em .55em;text-align:right;vertical-align:top}
th{background:#eef1f4}td.l,th.l{text-align:left}tr.bad td{background:#fde2e1}
.verdict{display:inline-block;padding:.3em .8em;border-radius:4px;font-weight:600}
.ok{background:#d9f2dc;color:#1b5e20}.misfit{background:#fde2e1;color:#8e1b16}
.fail{background:#fff0c2;color:#6d4c00}pre{background:#f4f6f8;padding:.7em;
overflow-x:auto;white-space:pre-wrap;word-break:break-all}figure{margin:1em 0}
figure img{max-width:100%;border:1px solid #e1e4e8}figcaption{font-size:.9em;
color:#555}ul.warn li{color:#8e1b16}.muted{color:#666;font-size:.9em}
"""


# ------------------------------------------------------------------ small helpers
def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(x: Any, fmt: str = ".6g") -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, float)):
        return format(x, fmt) if math.isfinite(float(x)) else "–"
    return _e(x)


def _table(
    head: Sequence[str],
    rows: Sequence[Sequence[str]],
    left: int = 1,
    bad: Sequence[bool] | None = None,
    cls: str = "",
) -> str:
    """An HTML table; the first `left` columns left-aligned; cells are HTML."""
    th = "".join(
        f'<th class="l">{_e(h)}</th>' if i < left else f"<th>{_e(h)}</th>"
        for i, h in enumerate(head)
    )
    body = []
    for r, row in enumerate(rows):
        tds = "".join(
            f'<td class="l">{c}</td>' if i < left else f"<td>{c}</td>"
            for i, c in enumerate(row)
        )
        mark = ' class="bad"' if bad is not None and bad[r] else ""
        body.append(f"<tr{mark}>{tds}</tr>")
    c = f' class="{cls}"' if cls else ""
    thead = f"<thead><tr>{th}</tr></thead>" if any(head) else ""
    return f"<table{c}>{thead}<tbody>{''.join(body)}</tbody></table>"


def _unit(u: str) -> str:
    """A unit for the page: `m^2` as m², `kg m^2` as kg m²."""
    return _e(u).replace("^2", "²").replace("^3", "³").replace("^5", "⁵")


def _read_json(path: str) -> Any:
    with open(path, encoding="utf-8") as f:
        try:
            return json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from None


# ------------------------------------------------------------------ units
def _system_units(summary: Mapping, system) -> dict[str, str]:
    """name -> unit of the system's parameters and initial-state names (from the
    given system, else the system file `fit.json` names; empty when unreadable)."""
    if system is None:
        path = (summary.get("inputs") or {}).get("system")
        if not path or not os.path.isfile(path):
            return {}
        try:
            from .._toml import load_toml
            from ..config._system_file import load_system

            system = load_system(load_toml(path))
        except (OSError, ValueError):
            return {}
    from ._free_names import free_names, state_units

    units = {e.name: e.unit for e in free_names(system).parameters}
    units.update(state_units(system))
    return units


def _unit_of(name: str, units: Mapping[str, str], channels: Sequence[Mapping]) -> str:
    """The unit of a fitted name (a record suffix `#k` dropped); a measurement
    parameter's from its channel (`gyro.bias[1]`: the channel's second component)."""
    base, _, rec = name.partition("#")
    if base in units:
        return units[base]
    ch, _, leaf = base.rpartition(".")
    if leaf == "scale":
        return "1"
    if leaf == "dt":
        return "s"
    if leaf.startswith("bias[") and leaf.endswith("]"):
        k = int(rec) if rec.isdigit() else 0
        comps = [c for c in channels if c.get("channel") == ch and c.get("record") == k]
        i = int(leaf[5:-1])
        if i < len(comps):
            return str(comps[i].get("unit", ""))
    return ""


# ------------------------------------------------------------------ sections
def _verdict(summary: Mapping) -> str:
    verdict = summary.get("verdict", summary.get("status", "unknown"))
    cls = "ok" if verdict == "converged" else "misfit" if verdict == "misfit" else "fail"
    words = {
        "converged": "converged; the model explains every channel",
        "misfit": "converged, but the model does not explain the data",
    }.get(verdict, f"{verdict}: not a converged fit")
    adq = summary.get("adequacy") or {}
    out = f'<p><span class="verdict {cls}">{_e(words)}</span></p>'
    if adq.get("summary"):
        out += f"<p>{_e(adq['summary'])}</p>"
    return out


def _convergence(summary: Mapping) -> str:
    rows = [
        ("status", _e(summary.get("status"))),
        ("message", _e(summary.get("message", ""))),
        ("iterations", _num(summary.get("iterations"), "d")),
        ("model evaluations", _num(summary.get("model_evaluations"), "d")),
        ("final cost", _num(summary.get("cost"))),
        ("gradient cosine", _num(summary.get("gradient_cosine"), ".3g")),
        ("wall time (s)", _num(summary.get("wall_time_s"), ".1f")),
    ]
    table = _table(["", ""], [[_e(a), b] for a, b in rows], left=2)
    log = summary.get("convergence_log") or []
    return table + _cost_svg(log) + _cost_table(log)


def _cost_table(log: Sequence[Mapping]) -> str:
    if not log:
        return ""
    rows = [
        [
            _num(h.get("outer"), "d"),
            _num(h.get("step"), "d"),
            _num(h.get("cost"), ".8g"),
            _num(h.get("accepted")),
            _num(h.get("step_norm"), ".3g"),
        ]
        for h in log
    ]
    return (
        "<details><summary>cost history, step by step</summary>"
        + _table(
            ["outer", "step", "cost", "accepted", "largest scaled step"], rows, left=0
        )
        + "</details>"
    )


_PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")


def _cost_points(log: Sequence[Mapping]) -> list[tuple[int, int, float]]:
    """(step index over the whole log, stage, cost) of every finite recorded cost."""
    out = []
    for i, h in enumerate(log):
        c = h.get("cost")
        if isinstance(c, (int, float)) and math.isfinite(c):
            out.append((i, int(h.get("outer") or 0), float(c)))
    return out


def _cost_svg(log: Sequence[Mapping]) -> str:
    """The cost of every recorded step as an inline SVG plot, one line per stage (the
    noise is re-estimated between stages, which rescales the cost); log scale when
    every cost is positive."""
    pts = _cost_points(log)
    if len(pts) < 2:
        return ""
    log_y = all(c > 0 for _, _, c in pts)
    ys = [math.log10(c) if log_y else c for _, _, c in pts]
    lo, hi = min(ys), max(ys)
    span = hi - lo or 1.0
    W, H, left, pad = 600, 200, 70, 22
    n = max(len(log) - 1, 1)

    def xy(i, y):
        x = left + (W - left - pad) * i / n
        return f"{x:.1f},{H - 2 * pad - (H - 3 * pad) * (y - lo) / span:.1f}"

    stages = sorted({s for _, s, _ in pts})
    lines, legend = [], []
    for k, stage in enumerate(stages):
        colour = _PALETTE[k % len(_PALETTE)]
        seg = " ".join(
            xy(i, y) for (i, s, _), y in zip(pts, ys, strict=True) if s == stage
        )
        lines.append(
            f'<polyline points="{seg}" fill="none" stroke="{colour}" stroke-width="1.5"/>'
        )
        legend.append(
            f'<text x="{W - pad}" y="{pad + 12 * (k + 1)}" font-size="10" '
            f'text-anchor="end" fill="{colour}">stage {stage}</text>'
        )
    top = f"{10**hi:.6g}" if log_y else f"{hi:.6g}"
    bottom = f"{10**lo:.6g}" if log_y else f"{lo:.6g}"
    scale = "log scale" if log_y else "linear scale"
    return (
        f'<figure><svg width="{W}" height="{H}" role="img" '
        f'aria-label="cost per solver step">'
        f'<rect x="{left}" y="{pad}" width="{W - left - pad}" height="{H - 3 * pad}" '
        f'fill="none" stroke="#ccd"/>{"".join(lines)}{"".join(legend)}'
        f'<text x="{left - 4}" y="{pad + 10}" font-size="10" text-anchor="end">'
        f"{_e(top)}</text>"
        f'<text x="{left - 4}" y="{H - 2 * pad}" font-size="10" text-anchor="end">'
        f"{_e(bottom)}</text>"
        f'<text x="{(W + left) / 2}" y="{H - 6}" font-size="11" text-anchor="middle">'
        f"solver step</text></svg>"
        f"<figcaption>Cost (weighted sum of squares) per solver step, {scale}; one "
        f"line per stage: the noise levels are re-estimated between stages, which "
        f"rescales the cost.</figcaption></figure>"
    )


def _parameters(summary: Mapping, units: Mapping, recovery: Sequence | None) -> str:
    truth = {r["name"]: r for r in recovery or ()}
    channels = summary.get("channels") or []
    head = [
        "parameter",
        "estimate",
        "std err",
        "std err (coloured)",
        "95 % interval",
        "unit",
        "start",
    ]
    if truth:
        head += ["truth", "(estimate - truth) / std err (coloured)"]
    rows, bad = [], []
    for p in summary.get("parameters") or []:
        deg = "value_deg" in p
        unit = "deg" if deg else _unit_of(p["name"], units, channels)
        f = 180.0 / math.pi if deg else 1.0
        ci = p.get("ci95") or [None, None]
        scaled = [
            None if v is None else f * v
            for v in (
                p.get("value"),
                p.get("std"),
                p.get("std_coloured"),
                ci[0],
                ci[1],
                p.get("start"),
            )
        ]
        notes = []
        if p.get("on_bound"):
            notes.append(f"on its {p['on_bound']} bound")
        if p.get("tie"):
            notes.append(f"tie: {p['tie']}")
        name = _e(p["name"]) + "".join(
            f'<br><span class="muted">{_e(n)}</span>' for n in notes
        )
        row = [
            name,
            _num(scaled[0]),
            _num(scaled[1], ".3g"),
            _num(scaled[2], ".3g"),
            f"[{_num(scaled[3], '.5g')}, {_num(scaled[4], '.5g')}]",
            _unit(unit),
            _num(scaled[5], ".5g"),
        ]
        z = None
        if truth:
            t = truth.get(p["name"], {})
            tv, z = t.get("truth"), t.get("z")
            tv = None if tv is None else f * tv
            row += [_num(tv), _num(z, "+.2f")]
        rows.append(row)
        bad.append(bool(p.get("on_bound")) or (z is not None and abs(z) > 3))
    out = _table(head, rows, bad=bad, cls="parameters")
    if truth:
        zs = [abs(r["z"]) for r in recovery if r.get("z") is not None]
        if zs:
            out += (
                f"<p>Recovery against the truth: largest |error| {max(zs):.2f} "
                f"standard errors over {len(zs)} parameters with a known truth "
                f"(rows beyond 3 are marked).</p>"
            )
    return out


def _fixed(summary: Mapping, units: Mapping) -> str:
    names = list(summary.get("fixed_parameters") or [])
    if not names:
        return "<p>No system parameter was held fixed.</p>"
    values = (summary.get("fitted") or {}).get("system") or {}
    rows = [[_e(n), _num(values.get(n)), _unit(units.get(n, ""))] for n in names]
    table = _table(["parameter", "value", "unit"], rows, cls="fixed")
    if len(rows) > 20:  # a long list: folded, opened on a click
        table = f"<details><summary>the {len(rows)} values</summary>{table}</details>"
    return (
        f"<p>{len(names)} system parameter{'s' * (len(names) != 1)} held at their "
        f"given values: they are not in the standard errors, which leave out their "
        f"uncertainty.</p>" + table
    )


def _identifiability(summary: Mapping) -> str:
    ident = summary.get("identifiability")
    corr = summary.get("correlation")
    if ident is None:
        return "<p>No uncertainty analysis in this fit.</p>"
    out = [
        f"<p>Condition number (column-scaled): "
        f"{_num(ident.get('condition_number'), '.3g')}</p>"
    ]
    warns = list(ident.get("warnings") or []) + list(summary.get("warnings") or [])
    if warns:
        out.append(
            '<ul class="warn">' + "".join(f"<li>{_e(w)}</li>" for w in warns) + "</ul>"
        )
    else:
        out.append("<p>No identifiability warning.</p>")
    for d in ident.get("null_directions") or []:
        terms = " ".join(f"{t['coefficient']:+.3g} {t['name']}" for t in d)
        out.append(f"<p>Unidentifiable direction: {_e(terms)}</p>")
    combos = [c for c in ident.get("combinations") or [] if not c.get("identifiable")]
    if combos:
        rows = [
            [
                _e(" ".join(f"{t['coefficient']:+.3g} {t['name']}" for t in c["terms"])),
                _num(c.get("relative_std"), ".3g"),
            ]
            for c in combos
        ]
        out.append(
            "<p>Weakly determined combinations (relative changes):</p>"
            + _table(["combination", "relative std"], rows)
        )
    if corr:
        flagged = corr.get("flagged") or []
        if flagged:
            rows = [[_e(f["a"]), _e(f["b"]), _num(f["r"], "+.3f")] for f in flagged]
            out.append(
                "<p>Highly correlated pairs:</p>"
                + _table(["parameter", "parameter", "r"], rows, left=2)
            )
        else:
            out.append("<p>No pair of estimates is highly correlated.</p>")
        out.append(_correlation_matrix(corr))
    return "".join(out)


def _correlation_matrix(corr: Mapping) -> str:
    names, matrix = corr.get("names") or [], corr.get("matrix") or []
    if not names or len(names) > 16:
        return ""
    rows = [
        [_e(n)] + [_num(r, "+.2f") for r in row]
        for n, row in zip(names, matrix, strict=False)
    ]
    return (
        "<details><summary>correlation matrix</summary>"
        + _table([""] + list(names), rows)
        + "</details>"
    )


def _adequacy(summary: Mapping) -> str:
    adq = summary.get("adequacy") or {}
    rows, bad = [], []
    for c in adq.get("channels") or []:
        label = c["channel"] + ("" if c.get("single") else f" {c['component']}")
        if c.get("record"):
            label += f" (record {c['record']})"
        rows.append(
            [
                _e(label),
                _unit(c.get("unit", "")),
                _num(c.get("n"), "d"),
                _num(c.get("rms"), ".3g"),
                _num(c.get("sigma_stated"), ".3g"),
                _num(c.get("sigma_fit"), ".3g"),
                _num(c.get("ratio"), ".3g"),
                _num(c.get("r2"), ".4f"),
                _num(c.get("tic"), ".2g"),
                _num(c.get("lag1"), "+.2f"),
                f"{_num(c.get('q'), '.3g')} / {_num(c.get('q_99'), '.3g')}",
                "explained" if c.get("explained") else "not explained",
                _e("; ".join(c.get("reasons") or [])),
            ]
        )
        bad.append(not c.get("explained", True))
    if not rows:
        return "<p>No adequacy statistics in fit.json.</p>"
    head = [
        "channel",
        "unit",
        "samples",
        "RMS",
        "stated sigma",
        "fitted sigma",
        "RMS / stated",
        "R²",
        "Theil",
        "lag-1",
        "Ljung-Box Q / 99 %",
        "verdict",
        "why",
    ]
    note = _criteria_words(adq.get("criteria") or {})
    return _table(head, rows, bad=bad, cls="adequacy") + (
        f'<p class="muted">Criteria: {_e(note)}.</p>' if note else ""
    )


def _criteria_words(crit: dict) -> str:
    """The adequacy criteria of `fit.json` in words (docs/fitting/adequacy.md)."""
    if not crit:
        return ""
    g = crit.get
    words = [
        f"a component with at least {g('min_samples', '?')} samples is not explained "
        f"when its RMS exceeds {g('rms_factor', '?')} times the stated sigma (unless "
        f"the error is under {100 * float(g('small_fraction', 0)):g} % of the "
        f"channel's spread), or when R² < 0 on a channel whose spread exceeds "
        f"{g('signal_factor', '?')} times its noise",
        f"without a stated sigma, also when the residual's lag-1 autocorrelation "
        f"exceeds {g('lag1_max', '?')}",
        f"Ljung-Box over {g('q_lags', '?')} lags",
    ]
    return "; ".join(words)


def _validation(out_dir: str, names: Sequence[str]) -> str:
    parts = []
    for n in names:
        data = _read_json(os.path.join(out_dir, n))
        rows = []
        for c in data.get("channels") or []:
            if isinstance(c, Mapping):
                rows.append(
                    [
                        _e(c.get("channel", "")) + " " + _e(c.get("component", "")),
                        _num(c.get("rms"), ".3g"),
                        _num(c.get("r2"), ".4f"),
                        _num(c.get("tic"), ".2g"),
                    ]
                )
        span = data.get("span") or []
        when = f": span [{span[0]:g}, {span[1]:g}] s" if len(span) == 2 else ""
        ok = "" if data.get("success", True) else " (the simulation failed)"
        head = f"<p><code>{_e(n)}</code>{_e(when)}{_e(ok)}</p>"
        parts.append(
            head + (_table(["channel", "RMS", "R²", "Theil"], rows) if rows else "")
        )
    return "".join(parts)


def _descent(data: Mapping) -> str:
    rows = []
    for name, ph in (data.get("phases") or {}).items():
        rows.append(
            [
                _e(name),
                _e(ph.get("trigger", "")),
                _num(ph.get("change_s"), ".4g"),
                _e(ph.get("change_from", "")),
                _num(ph.get("CdS"), ".4g"),
                _num(ph.get("std_coloured"), ".2g"),
            ]
        )
    out = [f"<p>Descent checks: {_e(data.get('status', ''))}</p>"]
    if rows:
        out.append(
            _table(
                ["phase", "trigger", "opens at (s)", "from", "CdS (m²)", "std err (m²)"],
                rows,
            )
        )
    items = list(data.get("misfit") or []) + list(data.get("warnings") or [])
    if items:
        out.append(
            '<ul class="warn">' + "".join(f"<li>{_e(w)}</li>" for w in items) + "</ul>"
        )
    return "".join(out)


def _figure_files(out_dir: str) -> list[str]:
    """The PNG figures kitejax wrote in `out_dir` (those its manifest lists; every
    PNG when there is no manifest), known kinds first."""
    names = sorted(n for n in os.listdir(out_dir) if n.endswith(".png"))
    manifest = os.path.join(out_dir, MANIFEST)
    if os.path.isfile(manifest):
        listed = set(_read_json(manifest).get("files") or {})
        names = [n for n in names if n in listed]

    def rank(n: str) -> tuple[int, str]:
        for i, (stem, _) in enumerate(_FIGURES):
            if n == f"{stem}.png" or n.startswith(f"{stem}_"):
                return i, n
        return len(_FIGURES), n

    return sorted(names, key=rank)


def _figures(out_dir: str) -> str:
    out = []
    captions = dict(_FIGURES)
    for n in _figure_files(out_dir):
        with open(os.path.join(out_dir, n), "rb") as f:
            data = base64.b64encode(f.read()).decode("ascii")
        stem = n[:-4].split("_record")[0]
        cap = captions.get(stem, stem.replace("_", " "))
        rec = n[:-4].partition("_record")[2]
        cap += f" (record {rec})" if rec else ""
        out.append(
            f'<figure><img alt="{_e(n)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_e(cap)} — <code>{_e(n)}</code></figcaption></figure>"
        )
    return (
        "".join(out) or "<p>No figures in the folder (fit with figures to see them).</p>"
    )


def _inputs(summary: Mapping, command: str | None) -> str:
    cmd = (
        f"<pre>{_e(command)}</pre>"
        if command
        else "<p>The command line was not recorded.</p>"
    )
    rows = [
        [_e(k), f"<code>{_e(v)}</code>"] for k, v in (summary.get("inputs") or {}).items()
    ]
    recs = [
        [f"record {k}", f"<code>{_e(r.get('source', ''))}</code>"]
        for k, r in enumerate(summary.get("records") or [])
    ]
    return cmd + _table(["input", "path"], rows + recs, left=2)


# ------------------------------------------------------------------ the page
def html_report(
    out_dir: str | os.PathLike, *, command: str | None = None, system=None
) -> str:
    """The HTML text of the report on the fit in `out_dir` (see the module
    docstring).

    **Arguments:**

    - `out_dir`: the fit's output folder (with its `fit.json`).
    - `command`: the command line that made the fit (shown as given).
    - `system`: the fitted system's template, for the parameters' units (default:
      the system file `fit.json` names, when it can be read).

    Raises `FileNotFoundError` without `fit.json`, `ValueError` for one that is not
    JSON.
    """
    out_dir = os.fspath(out_dir)
    path = os.path.join(out_dir, "fit.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no fit.json (not a kitejax fit folder?)")
    summary = _read_json(path)
    units = _system_units(summary, system)
    rec_path = os.path.join(out_dir, "recovery.json")
    recovery = _read_json(rec_path) if os.path.isfile(rec_path) else None
    validations = sorted(
        n
        for n in os.listdir(out_dir)
        if n.startswith("validation") and n.endswith(".json")
    )
    descent_path = os.path.join(out_dir, "descent.json")
    title = f"kitejax fit: {summary.get('system', '')} on {_record_names(summary)}"
    sections = [
        ("Verdict", _verdict(summary)),
        ("Parameters", _parameters(summary, units, recovery)),
        ("Convergence", _convergence(summary)),
        ("Identifiability and correlations", _identifiability(summary)),
        ("Channels: is the model adequate?", _adequacy(summary)),
        ("Fixed parameters", _fixed(summary, units)),
    ]
    if validations:
        sections.append(
            ("Validation on held-out data", _validation(out_dir, validations))
        )
    if os.path.isfile(descent_path):
        sections.append(("Descent", _descent(_read_json(descent_path))))
    if summary.get("profile"):
        sections.append(("Profile-likelihood intervals", _profile(summary["profile"])))
    sections += [
        ("Figures", _figures(out_dir)),
        ("Command and inputs", _inputs(summary, command)),
    ]
    body = "".join(f"<section><h2>{_e(h)}</h2>{s}</section>" for h, s in sections)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>"
        f"<h1>{_e(title)}</h1>"
        f'<p class="muted">Written by kitejax from <code>{_e(out_dir)}</code>.</p>'
        f"{body}</body></html>\n"
    )


def _record_names(summary: Mapping) -> str:
    """The records by name: a virtual drop's folder, else the log file's name."""
    names = []
    for r in summary.get("records") or []:
        src = str(r.get("source", ""))
        folder, base = os.path.split(src)
        names.append(os.path.basename(folder) if base == "log.csv" and folder else base)
    return ", ".join(names) or "(no record)"


def _profile(profile: Mapping) -> str:
    rows = []
    for name, p in profile.items():
        for level, lv in (p.get("levels") or {}).items():
            held = lv.get("holds_truth")
            rows.append(
                [
                    _e(name),
                    _e(level),
                    _num(p.get("estimate")),
                    _num(lv.get("lower"), ".6g"),
                    _num(lv.get("upper"), ".6g"),
                    "–" if held is None else _num(held),
                ]
            )
    return _table(
        [
            "parameter",
            "delta chi² level",
            "estimate",
            "lower",
            "upper",
            "holds the truth",
        ],
        rows,
    )


def write_html_report(
    out_dir: str | os.PathLike, *, command: str | None = None, system=None
) -> str:
    """Write `report.html` into the fit folder `out_dir` (atomically); returns its
    path. Arguments as [`html_report`][]."""
    text = html_report(out_dir, command=command, system=system)
    path = os.path.join(os.fspath(out_dir), REPORT_NAME)
    atomic_write_text(path, text)
    return path
