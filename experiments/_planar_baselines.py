"""The planar 1964-report ensemble of the benchmarks and its BASELINES (numba DP5, scipy):
members, per-member constants, the right-hand side in plain Python (`math`), a numba
Dormand-Prince 5(4) loop with the lock-step solver's algorithm, a scipy loop.

Import after `_bench_common.set_host_devices` (this module imports jax)."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np

import kitejax as kj

HERE = os.path.dirname(os.path.abspath(__file__))
FILE = os.path.join(HERE, "..", "data", "systems", "planar_1964.toml")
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
