"""Monte Carlo: a sampled design run in chunks through `simulate_ensemble`, summarised.

[`run_montecarlo`][] takes a [`Design`][] (from [`sample_design`][]: system parameters
by name, e.g. `"C_T[const]"`, `"wind.speed"`, and release conditions `"release.*"`),
runs it as fixed-size chunks of [`simulate_ensemble`][] (one compilation serves every
chunk: the last one is padded; a text progress bar on stderr), and computes each
member's [`quantities`][]. Members whose solve failed are flagged (`success`) and
excluded from [`summarise_montecarlo`][]; canopy members still in the air at `t1`
are counted and kept out of the landing statistics. Summaries never hold NaN: a
statistic of no members is `None`.

Several processes (`jax.distributed`): with `split_processes=True` each process runs
its contiguous slice of the design ([`process_slice`][]) and the per-member results
are gathered on every process (`multihost_utils.process_allgather`), so all of them
return the same result as one process running the whole design. Start JAX's runtime
in every process *before importing kitejax* (importing it already runs small JAX
computations, after which `jax.distributed.initialize` refuses):

    import jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU hosts
    jax.distributed.initialize("10.0.0.1:12355", num_processes=2, process_id=0)
    import kitejax as kj   # then run_montecarlo(..., split_processes=True)

On a SLURM cluster (`srun --ntasks=N python script.py`), `jax.distributed.initialize()`
without arguments reads the coordinator, process count and index from the job's
environment (`SLURM_STEP_NODELIST`, `SLURM_NTASKS`, `SLURM_PROCID`, ...).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..systems._base import AbstractSystem
from ._ensemble import batch_parameters, simulate_ensemble
from ._quantities import quantities, quantity_names
from ._release import RELEASE_PREFIX, apply_release, check_release_names
from ._sampling import Design, process_slice

__all__ = [
    "MonteCarloResult",
    "footprint_ellipses",
    "run_montecarlo",
    "summarise_montecarlo",
]

LANDING_QUANTITIES = frozenset(
    {"landing_x_N", "landing_y_E", "time_of_flight", "descent_rate_mean",
     "descent_rate_final"}
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """Per-member results of [`run_montecarlo`][] (NumPy arrays, member order of the
    design).

    - `design`: the [`Design`][] that was run;
    - `success`: solver finished without error; `impacted`: ended at the ground;
    - `quantities`: name -> `(members,)` values ([`quantity_names`][]); entries of
      failed members are NaN there (never in [`summarise_montecarlo`][]);
    - `t_end`: where each run stopped; `release_point`: nominal `(x_N, y_E)` of the
      release (canopy) or `None`; `has_ground`: whether the system has a ground.
    """

    design: Design
    success: np.ndarray
    impacted: np.ndarray
    quantities: dict[str, np.ndarray]
    t_end: np.ndarray
    release_point: tuple[float, float] | None
    has_ground: bool

    @property
    def n_failed(self) -> int:
        return int(np.sum(~self.success))

    def usable(self, name: str) -> np.ndarray:
        """Mask of members whose `name` enters the statistics."""
        ok = self.success & np.isfinite(self.quantities[name])
        if self.has_ground and name in LANDING_QUANTITIES:
            ok &= self.impacted
        return ok


class _Progress:
    """A text progress bar on stderr (no dependency), labelled with the command's
    running stage ("tornado", "Sobol indices", ...; "monte carlo" outside one). On a
    terminal one line is redrawn; elsewhere (a log file, a pipe) each chunk adds a line.
    """

    def __init__(self, total: int, enabled: bool, stream=None, width: int = 30):
        from .._stages import current_stage

        self.total, self.enabled, self.width = total, enabled, width
        self.stream = sys.stderr if stream is None else stream
        self.t_start = time.perf_counter()
        self.label = current_stage() or "monte carlo"
        isatty = getattr(self.stream, "isatty", None)
        self.redraw = bool(isatty and isatty())

    def update(self, done: int, failed: int) -> None:
        if not self.enabled:
            return
        from .._stages import said

        said()
        frac = done / max(self.total, 1)
        bar = "#" * int(round(frac * self.width))
        dt = time.perf_counter() - self.t_start
        eta = dt / frac - dt if frac > 0 else math.nan
        text = (f"{self.label} [{bar:<{self.width}}] {done}/{self.total} members, "
                f"{failed} failed, {dt:.1f} s elapsed, ETA {eta:.0f} s")  # fmt: skip
        if self.redraw:
            self.stream.write("\r" + text + ("\n" if done >= self.total else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def _split_names(system: AbstractSystem, names: Sequence[str]):
    release = [n for n in names if n.startswith(RELEASE_PREFIX)]
    params = [n for n in names if not n.startswith(RELEASE_PREFIX)]
    system._refs(params)  # ValueError naming unknown parameters
    check_release_names(system, release)
    return params, release


@eqx.filter_jit
def _prepare(system, y0, values, p_idx, r_idx, params, release):
    sysb = batch_parameters(system, params, values[:, p_idx])

    def one(s, v):
        return apply_release(s, y0, release, v)

    y0s = eqx.filter_vmap(one, in_axes=(eqx.if_array(0), 0))(sysb, values[:, r_idx])
    return sysb, y0s


@eqx.filter_jit
def _member_quantities(sysb, traj, t0, controls):
    def one(s, tr):
        return quantities(s, tr, t0, controls)

    return eqx.filter_vmap(one, in_axes=(eqx.if_array(0), eqx.if_array(0)))(sysb, traj)


def _run_local(system, y0, design, t0, t1, controls, chunk_size, progress, kw):
    params, release = _split_names(system, design.names)
    p_idx = np.array([design.names.index(n) for n in params], dtype=int)
    r_idx = np.array([design.names.index(n) for n in release], dtype=int)
    n = design.values.shape[0]
    chunk = max(1, min(int(chunk_size), n))
    names = quantity_names(system)
    # the end time is kept apart from the quantities: a kind whose only quantity is the
    # generic "t_end" would otherwise append it twice
    out = {k: [] for k in (*names, "success", "impacted", "_t_end")}
    bar = _Progress(n, progress)
    failed = 0
    for start in range(0, n, chunk):
        vals = design.values[start : start + chunk]
        m = vals.shape[0]
        if m < chunk:  # pad: every chunk has one shape, one compilation
            vals = np.concatenate([vals, np.repeat(vals[-1:], chunk - m, axis=0)])
        sysb, y0s = _prepare(system, y0, jnp.asarray(vals), p_idx, r_idx,
                             tuple(params), tuple(release))  # fmt: skip
        traj = simulate_ensemble(sysb, y0s, t0, t1, controls=controls, **kw)
        qs = _member_quantities(sysb, traj, jnp.asarray(t0, float), controls)
        ok = np.asarray(traj.success)[:m]
        for k in names:
            out[k].append(np.where(ok, np.asarray(qs[k])[:m], np.nan))
        out["success"].append(ok)
        out["impacted"].append(np.asarray(traj.impacted)[:m] & ok)
        out["_t_end"].append(np.asarray(traj.t_end)[:m])
        failed += int(np.sum(~ok))
        bar.update(start + m, failed)
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}


def _gather(local: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """Concatenate every process's slice, in process order (all processes get all)."""
    from jax.experimental import multihost_utils

    count = jax.process_count()
    sizes = [process_slice(n, i, count) for i in range(count)]
    longest = max(s.stop - s.start for s in sizes)
    out = {}
    for k, v in local.items():
        v = np.asarray(v, dtype=float)
        pad = np.full(longest - v.shape[0], np.nan)
        g = np.asarray(multihost_utils.process_allgather(np.concatenate([v, pad])))
        out[k] = np.concatenate([g[i, : s.stop - s.start] for i, s in enumerate(sizes)])
    for k in ("success", "impacted"):
        out[k] = out[k] == 1.0
    return out


def run_montecarlo(
    system: AbstractSystem,
    y0,
    design: Design,
    t0,
    t1,
    *,
    controls=None,
    chunk_size: int = 256,
    progress: bool = True,
    split_processes: bool = False,
    **simulate_kwargs,
) -> MonteCarloResult:
    """Run every member of a design and compute its quantities of interest.

    **Arguments:**

    - `system`: the nominal system; `y0`: the nominal initial state.
    - `design`: a [`Design`][]: columns named by system parameters
      (`system.parameter_names()`) or release conditions (`release.*`).
    - `t0`, `t1`: time span (s); canopy runs end earlier at the ground.
    - `controls`: shared controls (or `None`).
    - `chunk_size`: members per [`simulate_ensemble`][] call (bounded memory, a
      progress step each).
    - `progress`: print a progress bar on stderr.
    - `split_processes`: under `jax.distributed` with several processes, evaluate
      this process's slice and gather (see the module notes).
    - `simulate_kwargs`: options of [`simulate`][] (`ts`, `rtol`, `atol`,
      `max_steps`, ...) and of [`simulate_ensemble`][] (`shard`).

    **Returns:** a [`MonteCarloResult`][].
    """
    n = design.values.shape[0]
    if split_processes and jax.process_count() > 1:
        # Each process runs its slice, sharded over its own local devices
        # (`simulate_ensemble` uses `jax.local_devices()`), and the slices are gathered.
        sl = process_slice(n, jax.process_index(), jax.process_count())
        local = _run_local(system, y0, design.take(sl), t0, t1, controls, chunk_size,
                           progress and jax.process_index() == 0,
                           simulate_kwargs)  # fmt: skip
        res = _gather(local, n)
    else:
        res = _run_local(
            system, y0, design, t0, t1, controls, chunk_size, progress, simulate_kwargs
        )
    has_ground = system.termination_height(t0, jnp.asarray(y0)) is not None
    release = None
    if has_ground:
        r0 = [float(x) for x in np.asarray(y0)[:2]]
        if "release.x_N" in design.names:
            r0[0] = float(np.mean(design.column("release.x_N")))
        if "release.y_E" in design.names:
            r0[1] = float(np.mean(design.column("release.y_E")))
        release = (r0[0], r0[1])
    qnames = quantity_names(system)
    return MonteCarloResult(
        design=design,
        success=np.asarray(res["success"], bool),
        impacted=np.asarray(res["impacted"], bool),
        quantities={k: np.asarray(res[k], float) for k in qnames},
        t_end=np.asarray(res["_t_end"], float),
        release_point=release,
        has_ground=has_ground,
    )


# ---------------------------------------------------------------- summaries

PERCENTILES = (1, 5, 25, 50, 75, 95, 99)


def _stats(x: np.ndarray) -> dict:
    """Mean, std, extremes and percentiles of finite values (None when empty)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"count": 0, "mean": None, "std": None, "min": None, "max": None,
                "percentiles": None}  # fmt: skip
    return {
        "count": int(x.size),
        "mean": float(np.mean(x)),
        "std": float(np.std(x, ddof=1)) if x.size > 1 else 0.0,
        "min": float(np.min(x)),
        "max": float(np.max(x)),
        "percentiles": {f"p{p}": float(np.percentile(x, p)) for p in PERCENTILES},
    }


def footprint_ellipses(points: np.ndarray, ks: Sequence[float] = (1.0, 2.0, 3.0)):
    """Covariance ellipses `(x - c)^T C^{-1} (x - c) = k^2` of a 2-D point cloud.

    **Arguments:**

    - `points`: `(n, 2)` landing points (`x_N`, `y_E`), n >= 3.
    - `ks`: the "k-sigma" levels.

    **Returns:** `{"center", "covariance", "ellipses": [...]}`; each ellipse has `k`,
    `semi_axes` (major, minor: `k sqrt(eigenvalues of C)`), `angle_deg` (major axis
    from north towards east), `probability` (`1 - exp(-k^2/2)`, what a Gaussian
    cloud holds inside: 39.3 %, 86.5 %, 98.9 %) and `fraction_inside` (what this
    cloud holds). `None` for fewer than 3 points.
    """
    P = np.asarray(points, float)
    P = P[np.all(np.isfinite(P), axis=1)]
    if P.shape[0] < 3:
        return None
    c = P.mean(axis=0)
    C = np.cov(P.T)
    w, V = np.linalg.eigh(C)
    w = np.clip(w[::-1], 0.0, None)
    V = V[:, ::-1]
    angle = math.degrees(math.atan2(V[1, 0], V[0, 0])) % 180.0
    d = P - c
    try:
        m2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(C), d)
    except np.linalg.LinAlgError:
        m2 = np.full(P.shape[0], np.inf)
    ells = [
        {
            "k": float(k),
            "semi_axes": [float(k * math.sqrt(w[0])), float(k * math.sqrt(w[1]))],
            "angle_deg": float(angle),
            "probability": float(1.0 - math.exp(-0.5 * k * k)),
            "fraction_inside": float(np.mean(m2 <= k * k)),
        }
        for k in ks
    ]
    return {"center": c.tolist(), "covariance": C.tolist(), "ellipses": ells}


def range_axes(points: np.ndarray, origin) -> tuple[np.ndarray, np.ndarray]:
    """Downrange (release -> mean landing point) and crossrange (to its right)
    distances of landing points (m)."""
    P = np.asarray(points, float)
    o = np.asarray(origin, float)
    mean = P.mean(axis=0) - o
    norm = float(np.hypot(*mean))
    e = mean / norm if norm > 1e-9 else np.array([1.0, 0.0])  # north if no drift
    d = P - o
    down = d @ e
    cross = d @ np.array([-e[1], e[0]])  # right of downrange in NED (x north, y east)
    return down, cross


def summarise_montecarlo(result: MonteCarloResult) -> dict:
    """Statistics of a Monte Carlo over its usable members (JSON-ready, no NaN).

    **Returns:** a dict with `members`, `succeeded`, `failed` (count and member
    indices), `landed`/`not_landed` (systems with a ground), `quantities` (per
    quantity: count, mean, std, min, max, percentiles 1..99) and, with a ground,
    `footprint`: the covariance ellipses ([`footprint_ellipses`][]), the downrange /
    crossrange statistics from the release point, and the radial miss distance from
    the mean landing point (its p50 is the CEP).
    """
    s = result
    out: dict = {
        "members": int(s.success.size),
        "succeeded": int(np.sum(s.success)),
        "failed": s.n_failed,
        "failed_members": np.flatnonzero(~s.success).tolist(),
        "seed": s.design.seed,
        "variables": {n: _stats(s.design.column(n)) for n in s.design.names},
        "quantities": {k: _stats(v[s.usable(k)]) for k, v in s.quantities.items()},
    }
    if not s.has_ground:
        return out
    out["landed"] = int(np.sum(s.impacted))
    out["not_landed"] = int(np.sum(s.success & ~s.impacted))
    if "landing_x_N" not in s.quantities:  # a kind without landing quantities
        return out
    ok = s.usable("landing_x_N") & s.usable("landing_y_E")
    P = np.stack([s.quantities["landing_x_N"], s.quantities["landing_y_E"]], 1)[ok]
    fp: dict = {"release_point": list(s.release_point), "points": int(P.shape[0])}
    fp["ellipses"] = footprint_ellipses(P)
    if P.shape[0] >= 1:
        down, cross = range_axes(P, s.release_point)
        fp["downrange"] = _stats(down)
        fp["crossrange"] = _stats(cross)
        fp["miss_distance"] = _stats(np.hypot(*(P - P.mean(axis=0)).T))
    out["footprint"] = fp
    return out
