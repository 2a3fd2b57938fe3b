"""An independent nonlinear MPC of the crowd scene in CasADi + IPOPT, the reference of
tests/test_mpc.py (never imported by the library): the dynamic unicycle, the zones' and
the constant-velocity humans' HOCBF rows written out symbolically (CasADi's own
derivatives), the same cost and knot slacks as :class:`fscbf.CBFMPC` with `nominal=None`
(every knot tracks `u_ref`) and `env_step=None`."""

from __future__ import annotations

import casadi as ca
import numpy as np


def _xdot(x, u):
    return ca.vertcat(x[3] * ca.cos(x[2]), x[3] * ca.sin(x[2]), u[1], u[0])


def _hocbf_row(h, t, x, u, alphas):
    """`psi_2 = d/dt psi_1 + alpha_2 psi_1`, `psi_1 = d/dt h + alpha_1 h` (linear
    class-K), the derivative along the unicycle."""
    f = _xdot(x, ca.DM.zeros(2))
    psi1 = ca.jacobian(h, t) + ca.jacobian(h, x) @ f + alphas[0] * h
    return ca.jacobian(psi1, t) + ca.jacobian(psi1, x) @ _xdot(x, u) + alphas[1] * psi1


def solve(
    x0,
    t0,
    u_ref,
    *,
    zones,
    zone_radius,
    humans,
    human_vel,
    human_active,
    human_radius,
    env_time,
    alphas,
    lo,
    hi,
    horizon,
    dt,
    rows="hocbf",
    gamma=0.1,
    w1=1e3,
    w2=1e3,
    start=None,
):
    """The nonlinear MPC's optimum `(U: (H, 2), sigma: (H,))` by IPOPT (tolerance 1e-12)."""
    H = horizon
    opti = ca.Opti()
    U = opti.variable(H, 2)
    S = opti.variable(H)
    t = ca.MX.sym("t")
    xs_ = ca.MX.sym("x", 4)
    us_ = ca.MX.sym("u", 2)
    members = []  # (h(t, x) symbolic), for every live member
    for c in np.asarray(zones):
        d = xs_[:2] - ca.DM(c)
        members.append(ca.dot(d, d) - zone_radius**2)
    for p, v, a in zip(
        np.asarray(humans), np.asarray(human_vel), np.asarray(human_active), strict=True
    ):
        if a:
            d = xs_[:2] - (ca.DM(p) + ca.DM(v) * (t - env_time))
            members.append(ca.dot(d, d) - human_radius**2)
    row_fns = [
        ca.Function("r", [t, xs_, us_], [_hocbf_row(h, t, xs_, us_, alphas)]) for h in members
    ]
    h_fns = [ca.Function("h", [t, xs_], [h]) for h in members]
    x = ca.DM(np.asarray(x0, float))
    traj = [x]
    for k in range(H):
        x = x + dt * _xdot(x, U[k, :].T)
        traj.append(x)
    cost = 0
    for k in range(H):
        tk = t0 + k * dt
        cost += ca.sumsqr(U[k, :].T - ca.DM(np.asarray(u_ref, float)))
        cost += w1 * S[k] + w2 * S[k] ** 2
        opti.subject_to(S[k] >= 0)
        opti.subject_to(opti.bounded(np.asarray(lo, float), U[k, :].T, np.asarray(hi, float)))
        for j in range(len(members)):
            if rows == "hocbf":
                g = row_fns[j](tk, traj[k], U[k, :].T)
            else:
                g = h_fns[j](tk + dt, traj[k + 1]) - (1 - gamma) * h_fns[j](tk, traj[k])
            opti.subject_to(g + S[k] >= 0)
    opti.minimize(cost)
    if start is not None:
        opti.set_initial(U, np.asarray(start, float))
    else:
        opti.set_initial(U, np.tile(np.asarray(u_ref, float), (H, 1)))
    opti.set_initial(S, 0.0)
    opti.solver(
        "ipopt",
        {"print_time": False},
        {
            "print_level": 0,
            "tol": 1e-12,
            "acceptable_tol": 1e-12,
            "max_iter": 3000,
            "sb": "yes",
            "mu_strategy": "adaptive",
        },
    )
    sol = opti.solve()
    return np.asarray(sol.value(U)).reshape(H, 2), np.asarray(sol.value(S)).reshape(H)
