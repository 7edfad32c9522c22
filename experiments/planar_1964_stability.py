"""Reproduce the 1964 report's worked example (section VI) with kitejax.

Prints a table of every number the report prints (the derivation of the eq 62 inputs,
eq 62 itself, the coefficients of eqs 63 and 65, eq 63a and its Routh test, the roots of
eq 66, the ratios of eq 69, the initial-condition system and constants B_i, A_i, the
constants of eq 70 and Table 1) beside kitejax's value, the difference, and, for each
one that differs beyond the report's rounding, its cause. Writes the table (text and
CSV) and a figure of alpha + beta against tau: nonlinear simulation (eqs 22-24), linear
closed form (eqs 47-52), the report's eq 70 and Table 1.

Usage: `python experiments/planar_1964_stability.py [--out DIR]`
(default `experiments/out/planar_1964_stability/`).
"""

from __future__ import annotations

import argparse
import os
import re

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

# Units of the report (ft, slug, lb) -> SI, exact definitions.
FT = 0.3048
SLUG = 14.59390294
LBF = 4.4482216152605
G_REPORT = 32.17  # ft/s^2, the report's g (symbols list)
RHO_REPORT = 2.378e-3  # slug/ft^3, sea level
R_FT = 2.5

EQ62 = dict(
    m_p=0.475,
    m_ax=0.1257,
    m_ay=0.1257,
    m_L=93.204,
    I_cm=4.36,
    I_a=2.13,
    L1=2.94,
    L2=2.94,
    dCN_dalpha=-0.676,
    C_T=1.08,
)

TABLE1_TAU = np.arange(0.0, 31.0, 2.0)
TABLE1_T = np.array(
    [0, 0.042, 0.085, 0.127, 0.170, 0.212, 0.254, 0.297, 0.339, 0.382, 0.424]
    + [0.466, 0.509, 0.551, 0.594, 0.636]
)
# As printed (OCR). The last entry is printed "0,148" without a sign.
TABLE1_DEG = np.array(
    [10.000, 7.780, 2.914, 0.736, -0.884, -1.384, -1.002, -0.569, -0.237, -0.066]
    + [-0.036, -0.056, -0.102, -0.136, -0.152, 0.148]
)
REPORT_ROOTS = np.array([-0.00553, -0.22348 + 0.31741j, -0.22348 - 0.31741j])


def half_ulp(printed: str) -> float:
    """Half a unit of the last printed digit ('0.1257' -> 5e-5, '610' -> 0.5)."""
    s = printed.strip().lstrip("+-")
    if "e" in s.lower():
        mant, exp = s.lower().split("e")
        return half_ulp(mant) * 10.0 ** int(exp)
    decimals = len(s.split(".")[1]) if "." in s else 0
    return 0.5 * 10.0**-decimals


class Table:
    def __init__(self):
        self.rows = []

    def add(self, group, name, printed, ours, cause="", tol=None):
        """One row: `printed` is the report's number as a string (complex allowed as
        'x+yj'), `ours` kitejax's value; flagged when |diff| > rounding (or `tol`)."""
        rep = complex(printed.replace(" ", "")) if "j" in printed else float(printed)
        ours = complex(ours) if isinstance(rep, complex) else float(np.real(ours))
        diff = ours - rep
        if tol is None:
            if isinstance(rep, complex):
                m = re.fullmatch(r"([+-]?[\d.]+)([+-][\d.]+)j", printed.replace(" ", ""))
                tol = max(half_ulp(m.group(1)), half_ulp(m.group(2)))
            else:
                tol = half_ulp(printed)
        agrees = abs(diff) <= tol * (1 + 1e-9)
        self.rows.append(
            dict(
                group=group,
                name=name,
                report=printed,
                kitejax=ours,
                diff=diff,
                agrees=agrees,
                cause="" if agrees else cause,
            )
        )

    @staticmethod
    def _fmt(x):
        if isinstance(x, complex):
            return f"{x.real:.6g}{x.imag:+.6g}j"
        return f"{x:.6g}"

    def text(self):
        lines = []
        head = (
            f"{'quantity':34s} {'report':>20s} {'kitejax':>22s} {'difference':>20s}  ok"
        )
        group = None
        for r in self.rows:
            if r["group"] != group:
                group = r["group"]
                lines += ["", f"== {group} ==", head]
            lines.append(
                f"{r['name']:34s} {r['report']:>20s} {self._fmt(r['kitejax']):>22s} "
                f"{self._fmt(r['diff']):>20s}  {'yes' if r['agrees'] else 'NO'}"
            )
            if r["cause"]:
                lines.append(f"{'':36s}cause: {r['cause']}")
        return "\n".join(lines[1:])

    def csv(self):
        out = ["group,quantity,report,kitejax,difference,within_rounding,cause"]
        for r in self.rows:
            cells = [
                r["group"],
                r["name"],
                r["report"],
                self._fmt(r["kitejax"]),
                self._fmt(r["diff"]),
                str(r["agrees"]).lower(),
                r["cause"],
            ]
            out.append(",".join('"' + c.replace('"', "'") + '"' for c in cells))
        return "\n".join(out) + "\n"


def modal_from_roots(system, roots, alpha0):
    """kitejax's eqs 49-52 evaluated at given roots (to separate the report's root
    errors from its later arithmetic)."""
    roots = jnp.asarray(roots)
    mats = jax.vmap(lambda l: kj.characteristic_matrix(system, l))(roots)
    ratios = -mats[:, 1, 1] / mats[:, 1, 0]
    lhs = jnp.stack([ratios, jnp.ones_like(ratios), (ratios + 1) * roots])
    b = jnp.linalg.solve(lhs, jnp.array([alpha0, 0.0, 0.0], dtype=lhs.dtype))
    return np.asarray(ratios), np.asarray(ratios * b), np.asarray(b)


def eq70(tau, c):
    """The report's eq 70 with constants c (amplitudes, phases, roots)."""
    n, m, l1 = c["n"], c["m"], c["l1"]
    alpha = c["A1"] * np.exp(l1 * tau) + c["amp_a"] * np.exp(n * tau) * np.cos(
        m * tau - c["phi_a"]
    )
    beta = c["B1"] * np.exp(l1 * tau) + c["amp_b"] * np.exp(n * tau) * np.cos(
        m * tau - c["phi_b"]
    )
    return alpha + beta


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--out", default=os.path.join("experiments", "out", "planar_1964_stability")
    )
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    print(f"writing to {args.out}/")

    r_si = R_FT * FT
    rho_si = RHO_REPORT * SLUG / FT**3
    g_si = G_REPORT * FT
    system = kj.PlanarParachuteLoad(**EQ62, r=r_si, rho=rho_si, g=g_si)
    system.dimensionless()
    unit_mass = np.pi * RHO_REPORT * R_FT**3  # slug
    unit_inertia = np.pi * RHO_REPORT * R_FT**5  # slug ft^2
    t = Table()

    # ---------------------------------------------------------- derivation of eq 62
    grp = "section VI: derivation of the eq 62 inputs"
    sigma_si = 7 * kj.OZ_PER_SQYD_IN_KG_PER_M2
    geo = kj.ribless_guide_surface(r_si, rho_si, sigma_si, K=0.3)
    t.add(grp, "V / (pi r^3) (eq 57)", "0.419", float(geo.volume) / (np.pi * r_si**3))
    t.add(grp, "S / (pi r^2) (eq 57)", "1.867", float(geo.surface) / (np.pi * r_si**2))
    t.add(
        grp,
        "cloth 7 oz/yd^2 (slug/ft^2)",
        "1.51107e-3",
        sigma_si / SLUG * FT**2,
        "the report divides the 7 oz weight by its g = 32.17 ft/s^2; kitejax uses "
        "the mass (7 avoirdupois oz), i.e. standard g = 32.174: 0.012 % apart",
    )
    t.add(
        grp,
        "m_p / (pi r^2) (slug/ft^2)",
        "2.821e-3",
        float(geo.cloth_mass) / SLUG / (np.pi * R_FT**2),
        "cloth mass per area as above (0.012 %)",
    )
    t.add(grp, "m_p_bar (eq 59)", "0.475", float(geo.m_p_bar))
    t.add(grp, "m_e_bar (eq 61)", "0.419", float(geo.m_e_bar))
    t.add(
        grp,
        "m_a_bar = K m_e_bar (eq 60)",
        "0.1257",
        float(geo.m_a_bar),
        "the report multiplies the rounded 0.419; the exact volume coefficient "
        "0.41932 gives 0.3 * 0.41932 = 0.12580",
    )
    t.add(grp, "L1 = L2 = 7.34 ft / r", "2.94", 7.34 / R_FT)
    i_a = float(kj.apparent_moment_of_inertia(2.936, 0.187))
    t.add(
        grp,
        "I_a_bar = (4/3) 2.936^2 A, A=0.187",
        "2.13",
        i_a,
        "the report's own formula gives 2.149 (+0.9 %); 2.13 is not reproducible "
        "from A = 0.187 and L = 2.936 r (it would need A = 0.1853)",
    )
    m_l = 350.0 / G_REPORT / unit_mass
    t.add(
        grp,
        "m_L_bar = (350 lb / g) / (pi rho r^3)",
        "93.204",
        m_l,
        "rounding of pi, rho or g in the report's hand calculation (0.002 %)",
    )
    # I_cm from the printed cm offset: load 0.0385 ft below the system cm, cloth mass
    # on the other side at m_L d_L / m_p; point masses (cloth as a point at its cm).
    m_p_slug = EQ62["m_p"] * unit_mass
    m_l_slug = EQ62["m_L"] * unit_mass
    d_l = 0.0385
    d_p = m_l_slug * d_l / m_p_slug
    i_cm = (m_l_slug * d_l**2 + m_p_slug * d_p**2) / unit_inertia
    t.add(
        grp,
        "I_cm_bar from the 0.0385 ft offset",
        "4.36",
        i_cm,
        "the 0.0385 ft offset is itself rounded (3 digits)",
    )
    t.add(grp, "dCN/dalpha_s of Ref 6 (per rad)", "0.825", 0.0144 * 180 / np.pi)
    t.add(grp, "dCN/dalpha = -0.82 * 0.825", "-0.676", -0.82 * 0.825)
    v0_ft = float(system.v0()) / FT
    t.add(
        grp,
        "v0 (ft/s) from eq 36",
        "117.8",
        v0_ft,
        "eq 36 has W = W_L + W_p = 351.78 lb; the report used the 350 lb load alone "
        f"(sqrt(2*350/(C_T rho pi r^2)) = "
        f"{np.sqrt(2 * 350 / (1.08 * RHO_REPORT * np.pi * R_FT**2)):.2f} ft/s)",
    )

    # ---------------------------------------------------------- eq 62 as used
    grp = "eq 62: inputs (used as printed)"
    for name, value in EQ62.items():
        t.add(grp, name, f"{value}", float(getattr(system, name)))

    # ---------------------------------------------------------- eqs 63, 65, 63a
    coeffs = np.asarray(kj.frequency_coefficients(system))
    simple = np.asarray(kj.simplified_frequency_coefficients(system))
    grp = "eq 63: frequency equation (45) a l^3 + b l^2 + c l + d"
    cause_a = (
        "report arithmetic: a = (I_cm + I_a)(m_p + m_ay + m_L) = 6.49 * 93.8047 = "
        "608.79; 610 would need I_cm + I_a = 6.50"
    )
    cause_c = (
        "report arithmetic: c = -(1/2)(m_p + m_ay + m_L) L1 dCN/dalpha = 0.338 * "
        "93.8047 * 2.94 = 93.22 (0.3 % below the printed 93.5)"
    )
    t.add(grp, "a", "610", coeffs[0], cause_a)
    t.add(grp, "b", "276", coeffs[1])
    t.add(grp, "c", "93.5", coeffs[2], cause_c)
    t.add(grp, "d", "0.537", coeffs[3])
    grp = "eq 65: simplified frequency equation (64)"
    printed_65 = ["605", "272", "92.6", "0.537"]
    for name, printed, value in zip("abcd", printed_65, simple, strict=True):
        t.add(grp, name, printed, value)
    grp = "eq 63a: eq 63 divided by a; Routh (eq 53)"
    monic = coeffs / coeffs[0]
    t.add(grp, "b / a", "0.4525", monic[1], "a is 608.79, not 610 (see eq 63)")
    t.add(
        grp,
        "c / a",
        "0.1533",
        monic[2],
        "a and c as in eq 63 (93.5 / 610 = 0.15328; 93.216 / 608.79 = 0.15312)",
    )
    t.add(
        grp,
        "d / a",
        "0.000881",
        monic[3],
        "a and d as above: 0.537 / 610 = 0.000880 even with the printed numbers",
    )
    routh = kj.routh_criteria(coeffs)
    t.add(
        grp,
        "b c - d (monic)",
        "0.0684",
        float(routh.margin),
        "propagated from the eq 63 coefficients (0.4525 * 0.1533 - 0.000881 = "
        "0.06849 rounds to 0.0685)",
    )

    # ---------------------------------------------------------- eq 66 roots
    grp = "eq 66: roots (per tau)"
    roots = np.asarray(kj.frequency_roots(coeffs))
    own = np.roots([1.0, 0.4525, 0.1533, 0.000881])
    own_real = own[np.isreal(own)].real[0]
    t.add(
        grp,
        "l1 (slow, real)",
        "-0.00553",
        roots[0].real,
        "the report's cubic solution is inaccurate: its own eq 63a has the real root "
        f"{own_real:.7f}; kitejax's eq 63 (a = 608.79, c = 93.22) gives -0.0058569",
    )
    t.add(
        grp,
        "l2 = n + i m",
        "-0.22348+0.31741j",
        roots[1],
        "the report's cubic solution: its own eq 63a gives "
        f"{own[0].real:.5f}{own[0].imag:+.5f}i; with exact coefficients "
        f"{roots[1].real:.5f}{roots[1].imag:+.5f}i (0.1 %)",
    )
    t.add(grp, "l3 = n - i m", "-0.22348-0.31741j", roots[2], "as l2")

    # ---------------------------------------------------------- eq 69, B_i, A_i
    modal = kj.modal_response(system, np.radians(10.0))
    rep_ratios, rep_a, rep_b = modal_from_roots(system, REPORT_ROOTS, 0.1745)
    ratios, a_i, b_i = (np.asarray(x) for x in (modal.ratios, modal.A, modal.B))
    grp = "eq 69: A_i / B_i = -a22/a21 (eq 52)"
    # The report evaluates eq 52 with rounded coefficients (eq 69 as printed).
    rounded = -(6.49 * REPORT_ROOTS**2 + 2.92 * REPORT_ROOTS) / (
        6.49 * REPORT_ROOTS**2 + 2.92 * REPORT_ROOTS + 0.994
    )
    a21 = complex(np.asarray(kj.characteristic_matrix(system, roots[1]))[1, 0])
    t.add(
        grp,
        "A1 / B1",
        "0.016307",
        ratios[0],
        "follows from the slow root: kitejax's eq 52 at the report's l1 = -0.00553 "
        f"gives {rep_ratios[0].real:.6f}",
    )
    for i, printed in ((1, "65.7543-34.7973j"), (2, "65.7543+34.7973j")):
        t.add(
            grp,
            f"A{i + 1} / B{i + 1}",
            printed,
            ratios[i],
            f"ill-conditioned: at l2 the denominator a21 = {abs(a21):.4f} in modulus "
            "(its terms are ~1), so 0.1 % in l2 moves the ratio by ~10 %; the report's "
            "roots with its rounded eq 69 coefficients (6.49, 2.92, 0.994) give "
            f"{Table._fmt(complex(rounded[i]))}, with kitejax's exact ones "
            f"{Table._fmt(complex(rep_ratios[i]))}",
        )
    grp = "eqs 49-51 with alpha = 10 deg, beta = 0, alpha' + beta' = 0"
    t.add(
        grp,
        "third equation: (1 + A1/B1) l1",
        "-0.00562",
        (1 + ratios[0]) * roots[0],
        "from l1 and A1/B1 (the report prints the whole equation with the opposite "
        "sign; the minus is restored here)",
    )
    t.add(
        grp,
        "third equation: (1 + A2/B2) l2",
        "-3.8749+28.9648j",
        (1 + ratios[1]) * roots[1],
        "from l2 and A2/B2 (sign restored as above)",
    )
    for i, printed in enumerate(
        ["-0.002856", "0.001428-0.000191j", "0.001428+0.000191j"]
    ):
        t.add(
            grp,
            f"B{i + 1}",
            printed,
            b_i[i],
            f"from the roots; at the report's roots kitejax gets "
            f"{Table._fmt(complex(rep_b[i]))}",
        )
    for i, printed in enumerate(
        ["-0.0000466", "0.087251-0.062250j", "0.087251+0.062250j"]
    ):
        t.add(
            grp,
            f"A{i + 1}",
            printed,
            a_i[i],
            f"from the roots; at the report's roots kitejax gets "
            f"{Table._fmt(complex(rep_a[i]))}",
        )

    # ---------------------------------------------------------- eq 70
    grp = "eq 70: alpha, beta = C1 e^{l1 tau} + C e^{n tau} cos(m tau - phi)"
    consts = dict(
        A1=a_i[0].real,
        amp_a=2 * abs(a_i[1]),
        phi_a=-np.angle(a_i[1]),
        B1=b_i[0].real,
        amp_b=2 * abs(b_i[1]),
        phi_b=-np.angle(b_i[1]),
        l1=roots[0].real,
        n=roots[1].real,
        m=roots[1].imag,
    )
    report_consts = dict(
        A1=-0.0000466,
        amp_a=0.214344,
        phi_a=0.62,
        B1=-0.002856,
        amp_b=0.002882,
        phi_b=0.133,
        l1=-0.00553,
        n=-0.22348,
        m=0.31741,
    )
    names = {
        "A1": "alpha: slow amplitude A1",
        "amp_a": "alpha: 2|A2|",
        "phi_a": "alpha: phase (rad)",
        "B1": "beta: slow amplitude B1",
        "amp_b": "beta: 2|B2|",
        "phi_b": "beta: phase (rad)",
        "l1": "slow exponent",
        "n": "damping exponent n",
        "m": "frequency m",
    }
    printed_c = dict(
        A1="-0.0000466",
        amp_a="0.214344",
        phi_a="0.62",
        B1="-0.002856",
        amp_b="0.002882",
        phi_b="0.133",
        l1="-0.00553",
        n="-0.22348",
        m="0.31741",
    )
    for key, label in names.items():
        t.add(grp, label, printed_c[key], consts[key], "from the roots (eq 66)")

    # ---------------------------------------------------------- Table 1
    tau_fine = np.linspace(0.0, 40.0, 801)
    y0 = system.initial_state(np.radians(10.0))
    ts_fine = jnp.asarray(tau_fine * float(system.time_scale()))
    traj = kj.simulate(system, y0, 0.0, ts_fine[-1], ts=ts_fine, rtol=1e-11, atol=1e-13)
    assert bool(traj.success)
    nonlinear_fine = np.degrees(np.asarray(traj.ys[:, 3]))
    linear_fine = np.degrees(np.asarray(modal.theta(tau_fine)))
    idx = np.searchsorted(tau_fine, TABLE1_TAU)
    nonlinear_tab = nonlinear_fine[idx]
    linear_tab = np.degrees(np.asarray(modal.theta(TABLE1_TAU)))
    eq70_tab = np.degrees(eq70(TABLE1_TAU, report_consts))
    grp = "Table 1: t (s) = tau r / v0"
    for tau_i, t_rep in zip(TABLE1_TAU, TABLE1_T, strict=True):
        t.add(
            grp,
            f"t at tau = {tau_i:g}",
            f"{t_rep:.3f}" if tau_i else "0",
            tau_i * float(system.time_scale()),
            "kitejax's v0 = 118.12 ft/s (eq 36 with the cloth weight); the printed "
            "column fits v0 = 117.90..117.92 ft/s, neither the printed 117.8 nor 118.12",
        )
    grp = "Table 1: alpha + beta (deg), linear closed form (kitejax eq 70)"
    table_rows = []
    for k, tau_i in enumerate(TABLE1_TAU):
        printed = f"{TABLE1_DEG[k]:.3f}"
        cause = (
            "the report's slow root -0.00553 (kitejax -0.005857) and the constants it "
            f"feeds; the report's own eq 70 gives {eq70_tab[k]:.4f}"
        )
        if abs(TABLE1_DEG[k] - eq70_tab[k]) > 0.005:
            cause += " (here Table 1 is closer to kitejax than to eq 70)"
        if tau_i in (4.0, 10.0):
            cause = (
                f"Table 1 contradicts the report's own eq 70, which gives "
                f"{eq70_tab[k]:.4f} deg here: an arithmetic error in the table"
            )
        if tau_i == 30.0:
            cause = (
                "the printed entry has no sign (OCR '0,148'); eq 70 gives "
                f"{eq70_tab[k]:.4f}: the minus is lost and the slow tail differs as above"
            )
        t.add(grp, f"tau = {tau_i:g}", printed, linear_tab[k], cause)
        table_rows.append(
            (tau_i, TABLE1_DEG[k], eq70_tab[k], linear_tab[k], nonlinear_tab[k])
        )

    text = t.text()
    text += "\n\n== Table 1 side by side (deg) ==\n"
    text += (
        f"{'tau':>5s} {'Table 1':>9s} {'report eq70':>12s} {'kitejax lin':>12s} "
        f"{'kitejax nonlin':>15s} {'nonlin-lin':>11s}\n"
    )
    for tau_i, rep, e70, lin, nl in table_rows:
        text += (
            f"{tau_i:5.0f} {rep:9.3f} {e70:12.4f} {lin:12.4f} {nl:15.4f} "
            f"{nl - lin:11.4f}\n"
        )
    dmax = np.max(np.abs(nonlinear_fine - linear_fine))
    n_bad = sum(not r["agrees"] for r in t.rows)
    text += (
        f"\nnonlinear (eqs 22-24) vs linear closed form at 10 deg: max |difference| = "
        f"{dmax:.4f} deg over tau in [0, 40] ({dmax / 10:.2%} of the amplitude)\n"
        f"{len(t.rows)} printed numbers compared, {len(t.rows) - n_bad} within the "
        f"report's rounding, {n_bad} differ (cause given for each)\n"
    )
    print(text)
    kj.atomic_write_text(os.path.join(args.out, "table.txt"), text)
    kj.atomic_write_text(os.path.join(args.out, "table.csv"), t.csv())

    # ---------------------------------------------------------- figure
    fig, (ax, ax2) = plt.subplots(
        2, 1, figsize=(9, 7.5), sharex=True, gridspec_kw=dict(height_ratios=[3, 1.3])
    )
    ax.plot(
        tau_fine, nonlinear_fine, color="C0", lw=2, label="kitejax nonlinear (eqs 22-24)"
    )
    ax.plot(
        tau_fine,
        linear_fine,
        "--",
        color="C1",
        lw=1.5,
        label="kitejax linear closed form (eqs 47-52)",
    )
    ax.plot(
        tau_fine,
        np.degrees(eq70(tau_fine, report_consts)),
        ":",
        color="0.3",
        label="report's eq 70 (printed constants)",
    )
    tab = TABLE1_DEG.copy()
    tab[-1] = -abs(tab[-1])  # sign lost in print, see table
    ok = ~np.isin(TABLE1_TAU, [4.0, 10.0])
    ax.plot(TABLE1_TAU[ok], tab[ok], "o", color="C3", ms=6, label="report's Table 1")
    ax.plot(
        TABLE1_TAU[~ok],
        tab[~ok],
        "x",
        color="C3",
        ms=9,
        mew=2,
        label="Table 1 entries contradicting eq 70 (tau = 4, 10)",
    )
    ax.axhline(0, color="k", lw=0.5)
    ax.set_ylabel("alpha + beta (deg)")
    ax.set_title("5 ft ribless guide surface parachute, 350 lb load: alpha0 = 10 deg")
    ax.legend()
    ax.grid(True, alpha=0.3)
    ax2.plot(
        tau_fine, nonlinear_fine - linear_fine, color="C0", label="nonlinear - linear"
    )
    ax2.plot(
        TABLE1_TAU[ok],
        tab[ok] - linear_tab[ok],
        "o",
        color="C3",
        label="Table 1 - kitejax linear",
    )
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_ylim(-0.06, 0.06)
    ax2.set_xlabel("tau = v0 t / r")
    ax2.set_ylabel("difference (deg)")
    ax2.legend(loc="lower right", fontsize=8)
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    png = os.path.join(args.out, "alpha_beta.png")
    kj.atomic_savefig(fig, png, dpi=120)
    plt.close(fig)
    print(f"wrote {args.out}/table.txt, table.csv, alpha_beta.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
