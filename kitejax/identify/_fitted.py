"""What a fit changed, as plain numbers: the `fitted` block of `fit.json`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["fitted_values", "record_t0"]


def record_t0(rec, names: Sequence[str]) -> float:
    """Start time of a fit record: its `t0`, else its channels' first model time."""
    if rec.t0 is not None:
        return float(rec.t0)
    return float(min(np.min(rec.log[n].model_times) for n in names))


def fitted_values(result) -> dict:
    """Everything a fit changed, in plain numbers (the `fitted` block of `fit.json`).

    **Returns:** a dict with `system` (every named system parameter -> fitted value,
    so that ties between parameters are carried whatever the free names were),
    `records` (per record: `t0`, `y0` and `measurements`: channel -> parameter ->
    value).
    """
    system = result.system
    names = list(system.parameter_refs())
    values = np.asarray(system.get_parameters(names), float)
    recs = []
    for k, rec in enumerate(result.records):
        meas = {}
        for ch, m in result.measurements[k].items():
            refs = m.parameter_refs(lambda r: r)
            meas[ch] = {
                n: float(np.asarray(r.where(m))[r.index]) for n, r in refs.items()
            }
        recs.append(
            dict(
                t0=record_t0(rec, result.channel_names[k]),
                y0=[float(v) for v in np.asarray(result.y0s[k])],
                measurements=meas,
            )
        )
    return dict(
        system={n: float(v) for n, v in zip(names, values, strict=True)}, records=recs
    )
