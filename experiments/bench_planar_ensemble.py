"""Benchmark: the planar seed-001 ensemble (10,000 members) against compiled scalar code.

The system of `data/systems/seed001.toml` in SI (the report's scales r = 0.762 m,
rho = 1.2256 kg/m^3, g = 9.8054 m/s^2), members with C_T and dCN_dalpha spread 5 %
(normal, seeded) and release angles alpha uniform in [-30, 30] deg, 10 s, rtol 1e-6,
atol 1e-8, 201 saved points. Timed in one process (second call; compile separately):

- kitejax `simulate_ensemble(method="lockstep")` (sharded over all host devices),
  the same with `shard=False` (one device), `method="vmap"` (vmapped diffrax), and a
  loop of single jitted `kj.simulate` calls (a subset, scaled);
- BASELINE numba: a compiled scalar Dormand-Prince 5(4) looping over every member, the
  same algorithm as the lock-step solver (dense output at the save times, the same
  error norm and controller), right-hand side with per-member constants precomputed;
- BASELINE scipy: `solve_ivp(method="RK45")` looping over a subset of members with a
  NumPy/`math` right-hand side (scaled to the whole ensemble: say so when quoting it).

Accuracy: each method's saved states against a tight reference (scipy DOP853,
rtol 1e-12, atol 1e-14) on a subset of members, as the max over members and times of
`|y - y_ref| / (atol + rtol |y_ref|)` with the benchmark's rtol/atol (1 = one
tolerance unit) and as the max absolute error of theta (rad).

The host devices: the script sets `XLA_FLAGS=--xla_force_host_platform_device_count`
to `--devices` (default: the number of cores) before importing jax, as a user must.

    python experiments/bench_planar_ensemble.py [--members 10000] [--devices 2]
"""

import argparse
import json
import math
import os
import sys
import time

_p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
_p.add_argument("--members", type=int, default=10_000)
_p.add_argument("--devices", type=int, default=os.cpu_count() or 1)
_p.add_argument("--scipy-members", type=int, default=200)
_p.add_argument("--loop-members", type=int, default=200)
_p.add_argument("--ref-members", type=int, default=50)
_p.add_argument("--repeats", type=int, default=5)
_p.add_argument("--skip-vmap", action="store_true")
ARGS = _p.parse_args() if __name__ == "__main__" else _p.parse_args([])
if "jax" not in sys.modules:
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_force_host_platform_device_count={ARGS.devices}"
    )

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
FILE = os.path.join(HERE, "..", "data", "systems", "seed001.toml")
OUT = os.path.join(HERE, "out", "bench_planar_ensemble")
SCALES = dict(r=0.762, rho=1.2256, g=9.8054)
T1, N_SAVE, RTOL, ATOL = 10.0, 201, 1e-6, 1e-8


def build(members, seed=0):
    """Base system, batched system, per-member parameter table and initial states."""
    base = kj.load_system(FILE).with_scales(**SCALES)
    rng = np.random.default_rng(seed)
    names = ["C_T", "dCN_dalpha"]
    p0 = np.asarray(base.get_parameters(names))
    vals = p0 * (1.0 + 0.05 * rng.standard_normal((members, 2)))
    alpha = rng.uniform(-np.pi / 6, np.pi / 6, members)
    sysb = kj.batch_parameters(base, names, vals)
    y0s = jax.vmap(lambda s, a: s.initial_state(a))(sysb, jnp.asarray(alpha))
    return base, sysb, vals, np.asarray(y0s)


def member_constants(base, vals):
    """Per-member constants of the scalar baselines (one row per member)."""
    d = {k: float(v) for k, v in base.parameters_dict().items()}
    r, g = SCALES["r"], SCALES["g"]
    rows = []
    for c_t, dcn in vals:
        v0 = math.sqrt(2.0 * (d["m_p"] + d["m_L"]) * g * r / c_t)
        rows.append(
            [
                d["m_p"] + d["m_ax"] + d["m_L"],
                d["m_p"] + d["m_ay"] + d["m_L"],
                d["I_cm"] + d["I_a"],
                d["m_ax"],
                d["m_ay"],
                d["L1"],
                d["L2"],
                dcn,
                c_t,
                v0,
                r / v0,
            ]
        )
    return np.asarray(rows)


# ---------------------------------------------------------------- BASELINE physics
def rhs_planar(y, p, out):
    """Report eqs 22-24 in SI from the dimensionless form (as kitejax's system)."""
    m1, m2, inertia, m_ax, m_ay, L1, L2, dcn, c_t, v0, tsc = (
        p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], p[10]
    )  # fmt: skip
    vx, vy, w, theta = y[0] / v0, y[1] / v0, y[2] * tsc, y[3]
    vcv_y = vy - w * L2
    q = 0.5 * (vx * vx + vcv_y * vcv_y)
    n_bar = dcn * math.atan2(-vcv_y, vx) * q
    wb = 0.5 * c_t
    dw = L1 * n_bar / inertia
    dvy = (m_ay * L2 * dw - n_bar - wb * math.sin(theta)) / m2 - vx * w
    dvx = (-m_ax * L2 * w * w - c_t * q + wb * math.cos(theta)) / m1 + vy * w
    out[0] = dvx * v0 / tsc
    out[1] = dvy * v0 / tsc
    out[2] = dw / (tsc * tsc)
    out[3] = w / tsc


def rhs_numpy(t, y, p):
    out = np.empty(4)
    rhs_planar(y, p, out)
    return out


# ---------------------------------------------------------------- BASELINE numba DP5
def make_numba_solver():
    import numba

    rhs = numba.njit(rhs_planar, cache=False, fastmath=False)
    A = np.zeros((7, 7))
    A[1, :1] = [1 / 5]
    A[2, :2] = [3 / 40, 9 / 40]
    A[3, :3] = [44 / 45, -56 / 15, 32 / 9]
    A[4, :4] = [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729]
    A[5, :5] = [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656]
    A[6, :6] = [35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84]
    E = np.array([71 / 57600, 0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525,
                  -1 / 40])  # fmt: skip
    D = np.array([-12715105075 / 11282082432, 0, 87487479700 / 32700410799,
                  -10690763975 / 1880347072, 701980252875 / 199316789632,
                  -1453857185 / 822651844, 69997945 / 29380423])  # fmt: skip

    @numba.njit(cache=False)
    def solve_one(p, y0, ts, t1, rtol, atol, ys):
        n = 4
        K = np.empty((7, n))
        y = y0.copy()
        yi = np.empty(n)
        t = 0.0
        rhs(y, p, K[0])
        # Hairer's initial step (as the lock-step solver).
        d0 = d1 = 0.0
        for i in range(n):
            sc = atol + rtol * abs(y[i])
            d0 += (y[i] / sc) ** 2
            d1 += (K[0, i] / sc) ** 2
        d0, d1 = math.sqrt(d0 / n), math.sqrt(d1 / n)
        h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
        for i in range(n):
            yi[i] = y[i] + h0 * K[0, i]
        rhs(yi, p, K[1])
        d2 = 0.0
        for i in range(n):
            d2 += ((K[1, i] - K[0, i]) / (atol + rtol * abs(y[i]))) ** 2
        d2 = math.sqrt(d2 / n) / h0
        dmax = max(d1, d2)
        h1 = max(1e-6, h0 * 1e-3) if dmax <= 1e-15 else (0.01 / dmax) ** 0.2
        dt = min(100.0 * h0, h1)
        k = 0
        while k < ts.shape[0] and ts[k] <= t:
            ys[k, :] = y
            k += 1
        steps = 0
        while True:
            target = t1
            hit = t + 1.01 * dt >= target
            h = target - t if hit else dt
            for s in range(1, 7):
                for i in range(n):
                    acc = 0.0
                    for m in range(s):
                        acc += A[s, m] * K[m, i]
                    yi[i] = y[i] + h * acc
                rhs(yi, p, K[s])
            en = 0.0
            for i in range(n):
                e = 0.0
                for m in range(7):
                    e += E[m] * K[m, i]
                sc = atol + rtol * max(abs(y[i]), abs(yi[i]))
                en += (h * e / sc) ** 2
            en = math.sqrt(en / n)
            steps += 1
            if en <= 1.0:
                fac = 10.0 if en == 0.0 else min(10.0, max(0.2, 0.9 * en**-0.2))
                t_new = target if hit else t + h
                # Save times in (t, t_new] from the dense output (Hairer's CONTD5).
                while k < ts.shape[0] and ts[k] <= t_new:
                    s_ = min(1.0, max(0.0, (ts[k] - t) / h))
                    for i in range(n):
                        dy = yi[i] - y[i]
                        b = h * K[0, i] - dy
                        d = 0.0
                        for m in range(7):
                            d += D[m] * K[m, i]
                        r4 = dy - h * K[6, i] - b
                        ys[k, i] = y[i] + s_ * (
                            dy + (1 - s_) * (b + s_ * (r4 + (1 - s_) * h * d))
                        )
                    k += 1
                t = t_new
                for i in range(n):
                    y[i] = yi[i]
                    K[0, i] = K[6, i]
                if hit:
                    ys[ts.shape[0] - 1, :] = y
                    return steps
            else:
                fac = max(0.2, min(1.0, 0.9 * en**-0.2)) if math.isfinite(en) else 0.2
            dt = h * fac

    @numba.njit(cache=False)
    def solve_all(P, Y0, ts, t1, rtol, atol, YS, steps):
        for b in range(P.shape[0]):
            steps[b] = solve_one(P[b], Y0[b], ts, t1, rtol, atol, YS[b])

    return solve_all


# ---------------------------------------------------------------- helpers
def timed(fn, repeats):
    """`(output, first call wall s, min wall s, min CPU s)` of `fn()`, later calls.

    CPU time (`time.process_time`, all threads of this process) is the fairer measure
    on a machine shared with other jobs for single-threaded code; wall time is the
    one that counts for the sharded runs (two threads).
    """
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn())
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return out, first, float(np.min(walls)), float(np.min(cpus))


def entry(wall, cpu, members, **more):
    return dict(us_per_member=wall / members * 1e6,
                cpu_us_per_member=cpu / members * 1e6, **more)  # fmt: skip


def scipy_solve(P, Y0, ts, method, rtol, atol):
    from scipy.integrate import solve_ivp

    out = []
    for p, y0 in zip(P, Y0, strict=True):
        sol = solve_ivp(rhs_numpy, (0.0, T1), y0, method=method, t_eval=ts,
                        rtol=rtol, atol=atol, args=(p,))  # fmt: skip
        assert sol.success, sol.message
        out.append(sol.y.T)
    return np.asarray(out)


def accuracy(ys, ref):
    """Max error in tolerance units and max |theta error| (rad) against `ref`."""
    ys = np.asarray(ys)
    units = np.abs(ys - ref) / (ATOL + RTOL * np.abs(ref))
    return float(units.max()), float(np.abs(ys[..., 3] - ref[..., 3]).max())


def main():
    B = ARGS.members
    base, sysb, vals, y0s = build(B)
    ts = np.linspace(0.0, T1, N_SAVE)
    P = member_constants(base, vals)
    n_ref = min(ARGS.ref_members, B)
    ref_idx = np.linspace(0, B - 1, n_ref).astype(int)
    t0r = time.perf_counter()
    ref = scipy_solve(P[ref_idx], y0s[ref_idx], ts, "DOP853", 1e-12, 1e-14)
    print(f"reference: scipy DOP853 rtol 1e-12 on {n_ref} members "
          f"({time.perf_counter() - t0r:.1f} s)")  # fmt: skip
    res = {"members": B, "devices": len(jax.devices()), "cpu_count": os.cpu_count()}
    kw = dict(ts=jnp.asarray(ts), rtol=RTOL, atol=ATOL)
    y0j = jnp.asarray(y0s)

    def kitejax_case(name, **opts):
        out, first, t, cpu = timed(
            lambda: kj.simulate_ensemble(sysb, y0j, 0.0, T1, **kw, **opts), ARGS.repeats
        )
        assert bool(np.all(np.asarray(out.success))), name
        acc = accuracy(np.asarray(out.ys)[ref_idx], ref)
        steps = float(np.mean(np.asarray(out.num_steps)))
        res[name] = entry(t, cpu, B, first_call_s=first, compile_s=first - t,
                          err_tol_units=acc[0], err_theta_rad=acc[1],
                          mean_steps=steps)  # fmt: skip

    kitejax_case("kitejax_lockstep_sharded", method="lockstep")
    kitejax_case("kitejax_lockstep_one_device", method="lockstep", shard=False)
    if not ARGS.skip_vmap:
        kitejax_case("kitejax_vmap_diffrax", method="vmap")

    # Loop of single jitted simulate calls (Tsit5, diffrax; one member per call).
    n_loop = min(ARGS.loop_members, B)
    members = [jax.tree_util.tree_map(lambda x, i=i: x[i], sysb) for i in range(n_loop)]
    single = jax.jit(lambda s, y: kj.simulate(s, y, 0.0, T1, **kw).ys)
    _, _, t, cpu = timed(
        lambda: [single(m, y0j[i]) for i, m in enumerate(members)], ARGS.repeats
    )
    res["kitejax_loop_of_single_jitted_simulate"] = entry(
        t, cpu, n_loop, members_timed=n_loop
    )

    # BASELINE: numba DP5 over all members.
    solve_all = make_numba_solver()
    YS = np.empty((B, N_SAVE, 4))
    steps = np.empty(B, np.int64)
    t0 = time.perf_counter()
    solve_all(P[:2], y0s[:2], ts, T1, RTOL, ATOL, YS[:2], steps[:2])
    t_compile = time.perf_counter() - t0
    _, _, t, cpu = timed(
        lambda: solve_all(P, y0s, ts, T1, RTOL, ATOL, YS, steps), ARGS.repeats
    )
    acc = accuracy(YS[ref_idx], ref)
    res["BASELINE_numba_dp5_loop"] = entry(
        t, cpu, B, compile_s=t_compile, err_tol_units=acc[0], err_theta_rad=acc[1],
        mean_steps=float(steps.mean()))  # fmt: skip

    # BASELINE: scipy RK45 over a subset (scaled per member), timed once.
    n_sc = min(ARGS.scipy_members, B)
    t0, c0 = time.perf_counter(), time.process_time()
    ys_sc = scipy_solve(P[:n_sc], y0s[:n_sc], ts, "RK45", RTOL, ATOL)
    t_sc, c_sc = time.perf_counter() - t0, time.process_time() - c0
    sub = [i for i, j in enumerate(ref_idx) if j < n_sc]
    acc = accuracy(ys_sc[ref_idx[sub]], ref[sub]) if sub else (float("nan"),) * 2
    res["BASELINE_scipy_rk45_loop"] = entry(
        t_sc, c_sc, n_sc, members_timed=n_sc, err_tol_units=acc[0],
        err_theta_rad=acc[1])  # fmt: skip

    report(res)


def report(res):
    base = {k: res[f"BASELINE_{k}"] for k in ("numba_dp5_loop", "scipy_rk45_loop")}
    print(
        f"\n{res['members']} members, {res['devices']} host device(s), "
        f"{res['cpu_count']} cores; per-member times of later calls (min of repeats)"
    )
    print(f"{'method':40s} {'wall us':>8s} {'cpu us':>8s} {'x numba':>8s} "
          f"{'cpu x nb':>8s} {'scipy/x':>8s} {'err(tol)':>9s} {'err th':>8s} "
          f"{'steps':>6s} {'compile':>8s}")  # fmt: skip
    for name, r in res.items():
        if not isinstance(r, dict):
            continue
        nb, sc = base["numba_dp5_loop"], base["scipy_rk45_loop"]
        r["ratio_to_numba_wall"] = r["us_per_member"] / nb["us_per_member"]
        r["ratio_to_numba_cpu"] = r["cpu_us_per_member"] / nb["cpu_us_per_member"]
        r["speedup_over_scipy_wall"] = sc["us_per_member"] / r["us_per_member"]
        print(f"{name:40s} {r['us_per_member']:8.1f} {r['cpu_us_per_member']:8.1f} "
              f"{r['ratio_to_numba_wall']:8.2f} {r['ratio_to_numba_cpu']:8.2f} "
              f"{r['speedup_over_scipy_wall']:8.0f} "
              f"{r.get('err_tol_units', np.nan):9.2g} "
              f"{r.get('err_theta_rad', np.nan):8.2g} "
              f"{r.get('mean_steps', np.nan):6.0f} "
              f"{r.get('compile_s', np.nan):8.2f}")  # fmt: skip
    print(
        "(x numba, scipy/x: wall-time ratios; cpu x nb: CPU-time ratio. scipy and "
        "the loop of single calls: a subset of members timed, scaled per member. "
        "err(tol): max |y - y_ref| / (atol + rtol |y_ref|) against DOP853 rtol "
        "1e-12; err th: max |theta error| in rad)"
    )
    os.makedirs(OUT, exist_ok=True)
    kj.atomic_write_text(os.path.join(OUT, "bench.json"), json.dumps(res, indent=2))
    print(f"wrote {os.path.abspath(OUT)}")


if __name__ == "__main__":
    main()
