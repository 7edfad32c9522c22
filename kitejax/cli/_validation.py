"""`kitejax fit` options around the fit: `--validate T0 T1` (held-out span) and the
recovery against a known truth (`truth.json` beside a log, or `--truth`)."""

from __future__ import annotations

import json
import os

__all__ = ["after_fit", "load_truths", "split_for_validation"]


# ----------------------------------------------------------------------------------------
# fit: validation span, recovery against the truth
# ----------------------------------------------------------------------------------------


def split_for_validation(log, span):
    """(log to fit, held-out log or None) for `--validate T0 T1`."""
    if span is None:
        return log, None
    from ..identify._validate import holdout_split

    return holdout_split(log, float(span[0]), float(span[1]))


def load_truths(args, log_paths) -> list:
    """Per LOG the parsed truth (`--truth`, else a `truth.json` beside it) or None."""
    given = getattr(args, "truth", None)
    if given is not None and len(given) != len(log_paths):
        raise ValueError(
            f"--truth: give one truth.json per LOG ({len(log_paths)}), got {len(given)}"
        )
    out = []
    for k, lp in enumerate(log_paths):
        if given is not None:
            path = given[k]
            if not os.path.exists(path):
                raise FileNotFoundError(f"--truth: {path!r} not found")
        else:
            lp = os.fspath(lp)
            folder = lp if os.path.isdir(lp) else os.path.dirname(lp)
            path = os.path.join(folder, "truth.json")
            if not os.path.exists(path):
                out.append(None)
                continue
        with open(path) as f:
            try:
                out.append(json.load(f))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}: not valid JSON ({e})") from None
    return out


def after_fit(result, args, truths, held, out_dir, inputs) -> dict:
    """Print and write the recovery (when a truth is known) and the validation (with
    `--validate`); returns the paths written."""
    from .._atomic import atomic_write_text
    from ..identify._validate import (
        format_recovery,
        truth_comparison,
        validate,
        write_validation,
    )

    paths = {}
    if any(t is not None for t in truths):
        rows = truth_comparison(result, truths)
        print()
        print(format_recovery(rows))
        path = os.path.join(out_dir, "recovery.json")
        atomic_write_text(path, json.dumps(rows, indent=1) + "\n")
        paths["recovery"] = path
    for k, held_log in enumerate(held):
        if held_log is None:
            continue
        val = validate(result, held_log, record=k)
        stem = "validation" if len(held) == 1 else f"validation_record{k}"
        got = write_validation(
            val, out_dir, inputs=inputs, plots=not args.no_plot, stem=stem
        )
        paths.update({f"{stem}.{a}": b for a, b in got.items()})
        print()
        print(val.table())
    return paths
