"""Identifiability analysis of a least-squares fit, and the report of a system identification.

From the information matrix F = J^T J of the log parameters (see :mod:`mbrax.sysid`):
which parameters the data excite, the conditioning of F, its null space and, when F is
singular, the identifiable combinations (monomials prod theta_i^w_i with w orthogonal to the
null space), standard errors on the identifiable directions, and the warnings that explain it
all in words. :func:`format_table` prints a :class:`~mbrax.sysid.SysIdResult`.
"""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction
from typing import Any

import numpy as np

from mbrax.sysid.result import Combination, SysIdResult


def data_warnings(x0, us, targets) -> list[str]:
    msgs = []
    u = us.reshape(-1, us.shape[-1])
    if np.all(np.ptp(u, axis=0) <= 1e-9 * (1.0 + np.max(np.abs(u)))):
        level = "zero" if np.max(np.abs(u)) <= 1e-12 else "constant"
        msgs.append(
            f"the input is {level} throughout the data: parameters acting through the input "
            "(e.g. the actuator gear) are not excited; use an excitation signal "
            "(random steps, chirp, PRBS)"
        )
    x = np.concatenate([x0, targets.reshape(-1, targets.shape[-1])], axis=0)
    still = np.flatnonzero(np.ptp(x, axis=0) <= 1e-9 * (1.0 + np.max(np.abs(x), axis=0)))
    if still.size:
        msgs.append(
            f"state component(s) {still.tolist()} never move in the data: parameters that act "
            "through them are not excited"
        )
    return msgs


def analyse(
    fisher, names, phi, sigma2, m, rcond, ill_conditioned, poor_rel_se, exact_symmetry
) -> dict:
    """Excitation, conditioning, null space and standard errors from the information
    matrix ``fisher`` [n, n] of the log parameters. ``exact_symmetry(directions[k, n])`` says
    which null directions are exact (global) scaling symmetries of the predictions."""
    n = len(names)
    msgs = []
    d = np.sqrt(np.maximum(np.diag(fisher), 0.0))
    excitation = d / np.sqrt(m)
    excited = d > max(1e-12 * np.sqrt(m), 1e-8 * (d.max() if n else 0.0))
    for i in np.flatnonzero(~excited):
        msgs.append(
            f"parameter '{names[i]}' is not excited by the data: it has no effect on the "
            "predictions (e.g. zero or constant input, or a state that never moves), so it "
            "cannot be identified"
        )
    ev_all = np.linalg.eigvalsh(fisher) if n else np.zeros(0)
    cond = float(ev_all[-1] / ev_all[0]) if n and ev_all[0] > 0 else float("inf")

    e = np.flatnonzero(excited)
    null = [np.eye(n)[i] for i in np.flatnonzero(~excited)]
    cov = np.zeros((n, n))
    sv = np.zeros(0)
    cond_scaled = float("inf") if e.size < n else 1.0
    weak_dirs = []
    if e.size:
        de = d[e]
        fn = fisher[np.ix_(e, e)] / np.outer(de, de)
        ev, vecs = np.linalg.eigh(fn)
        ev = np.maximum(ev, 0.0)
        sv = np.sqrt(ev[::-1])
        keep = ev > rcond * ev[-1]
        if e.size == n:
            cond_scaled = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
        for k in np.flatnonzero(~keep):
            dirn = np.zeros(n)
            dirn[e] = vecs[:, k] / de
            null.append(dirn / np.linalg.norm(dirn))
        for k in np.flatnonzero(keep):
            if ev[k] * ill_conditioned < ev[-1]:
                dirn = np.zeros(n)
                dirn[e] = vecs[:, k] / de
                weak_dirs.append(dirn / np.linalg.norm(dirn))
        inv = (vecs[:, keep] / ev[keep]) @ vecs[:, keep].T
        cov[np.ix_(e, e)] = sigma2 * inv / np.outer(de, de)
    null_arr = np.array(null).reshape(-1, n)
    log_se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    involved = np.any(np.abs(null_arr) > 1e-6, axis=0) if null_arr.size else np.zeros(n, bool)
    log_se = np.where(involved, np.inf, log_se)

    combinations: tuple[Combination, ...] = ()
    structural = [v for v in null if np.count_nonzero(np.abs(v) > 1e-6) > 1]
    for v in structural:
        which = [names[i] for i in np.flatnonzero(np.abs(v) > 1e-6)]
        msgs.append(
            "J^T J is singular: the parameters "
            + ", ".join(f"'{s}'" for s in which)
            + " are not identifiable separately (changing them along log-direction "
            + _direction(v, names)
            + " leaves the predictions unchanged)"
        )
    if structural:
        combos, simple = _combinations(null_arr)
        simple = simple and bool(np.all(exact_symmetry(np.array(structural))))
        if simple:
            combinations = tuple(
                Combination(
                    label=_label(w, names),
                    exponents={names[i]: float(w[i]) for i in np.flatnonzero(w)},
                    value=float(np.exp(w @ phi)),
                    std_error=float(np.exp(w @ phi) * np.sqrt(max(w @ cov @ w, 0.0))),
                )
                for w in combos
            )
            nontrivial = [c.label for c in combinations if len(c.exponents) > 1]
            single = [c.label for c in combinations if len(c.exponents) == 1]
            msg = "only the combination(s) " + ", ".join(nontrivial) + " are identifiable"
            if single:
                msg += " (and, separately, " + ", ".join(single) + ")"
        else:
            involved_names = [names[i] for i in np.flatnonzero(involved)]
            msg = (
                f"only {len(combos) - (n - len(involved_names))} independent combination(s) of "
                + ", ".join(involved_names)
                + " are identifiable, and they are not simple products of powers (rather sums"
                " such as I + m l^2; the null directions are local): fix some of these"
                " parameters, or identify base parameters"
            )
        msgs.append(msg)
    for v in weak_dirs:
        msgs.append(
            f"J^T J is ill-conditioned (scaled condition number above {ill_conditioned:.0e}): "
            "the data barely separate the parameters along log-direction " + _direction(v, names)
        )
    for i in range(n):
        if excited[i] and np.isfinite(log_se[i]) and log_se[i] > poor_rel_se:
            msgs.append(
                f"parameter '{names[i]}' is poorly determined: relative standard error "
                f"{100 * log_se[i]:.0f}% (the data barely excite it)"
            )
    return dict(
        warnings=msgs,
        excitation=excitation,
        cond=cond,
        cond_scaled=cond_scaled,
        sv=sv,
        cov=cov,
        log_se=log_se,
        null=null_arr,
        combinations=combinations,
    )


def _combinations(null: np.ndarray) -> tuple[list[np.ndarray], bool]:
    """Exponent vectors w spanning the complement of the null space (as sparse as the reduced
    row echelon form of the null directions makes them), and whether they are simple (small
    rational exponents, as an exact scaling symmetry gives)."""
    rr = null.astype(float).copy()
    k, n = rr.shape
    pivots = []
    row = 0
    for col in range(n):
        if row >= k:
            break
        mags = np.abs(rr[row:, col])
        if mags.max() < 1e-8:
            continue
        piv = row + int(np.argmax(mags))
        rr[[row, piv]] = rr[[piv, row]]
        rr[row] /= rr[row, col]
        for r2 in range(k):
            if r2 != row:
                rr[r2] -= rr[r2, col] * rr[row]
        pivots.append(col)
        row += 1
    rr[np.abs(rr) < 1e-8] = 0.0
    simple = bool(np.all(np.abs(rr) <= 6.0)) and all(
        abs(float(Fraction(v).limit_denominator(6)) - v) < 1e-3 for v in rr.ravel()
    )
    out = []
    for j in range(n):
        if j in pivots:
            continue
        wv = np.zeros(n)
        wv[j] = 1.0
        for r_i, pc in enumerate(pivots):
            wv[pc] = -rr[r_i, j]
        wv = np.array([_nice(v) for v in wv])
        if not np.any(wv > 0):
            wv = -wv
        out.append(wv)
    return out, simple


def _nice(v: float) -> float:
    """Round an exponent to a simple fraction when it is close to one."""
    frac = Fraction(v).limit_denominator(6)
    return float(frac) if abs(float(frac) - v) < 1e-3 else float(v)


def _power(name: str, e: float) -> str:
    if e == 1:
        return name
    frac = Fraction(e).limit_denominator(6)
    txt = str(frac) if abs(float(frac) - e) < 1e-9 else f"{e:.3g}"
    return f"{name}^{txt}" if "/" not in txt else f"{name}^({txt})"


def _label(w: np.ndarray, names: Sequence[str]) -> str:
    num = [_power(names[i], w[i]) for i in range(len(w)) if w[i] > 0]
    den = [_power(names[i], -w[i]) for i in range(len(w)) if w[i] < 0]
    top = " * ".join(num) if num else "1"
    if not den:
        return top
    bottom = den[0] if len(den) == 1 else "(" + " * ".join(den) + ")"
    return f"{top} / {bottom}"


def _direction(v: np.ndarray, names: Sequence[str]) -> str:
    scale = np.max(np.abs(v))
    parts = [f"{v[i] / scale:+.2g} {names[i]}" for i in range(len(v)) if abs(v[i]) > 1e-6 * scale]
    return "(" + ", ".join(parts) + ")"


# ---------------------------------------------------------------------------------------------
# Report


def format_table(result: SysIdResult, true: Any = None) -> str:
    """A plain-text parameter table (name, estimate, std error, and with ``true`` — a params
    NamedTuple or a dict — the true value and the % error), then the fit diagnostics,
    identifiable combinations and warnings."""
    if true is not None and not isinstance(true, dict):
        true = true._asdict()
    head = f"{'parameter':<16} {'estimate':>12} {'std error':>11} {'rel. s.e.':>9}"
    if true is not None:
        head += f" {'true':>12} {'error':>9}"
    lines = [head, "-" * len(head)]
    for i, name in enumerate(result.names):
        est, se = result.estimates[i], result.std_errors[i]
        rel = f"{100 * se / est:8.3f}%" if np.isfinite(se) else f"{'n/a':>9}"
        se_txt = f"{se:11.4g}" if np.isfinite(se) else f"{'unident.':>11}"
        line = f"{name:<16} {est:12.6g} {se_txt} {rel}"
        if true is not None and name in true:
            tv = float(true[name])
            err = f"{100 * (est - tv) / tv:+8.3f}%" if tv != 0 else f"{'':>9}"
            line += f" {tv:12.6g} {err}"
        lines.append(line)
    lines.append("")
    lines.append(
        f"residual RMS {result.residual_rms:.4g} over {result.n_residuals} residuals "
        f"(sigma^2 {result.sigma2:.3g}); {result.iterations} iterations, "
        + ("converged" if result.converged else "NOT converged")
    )
    lines.append(
        f"condition number of J^T J: {result.condition_number:.3g} (log parameters), "
        f"{result.condition_number_scaled:.3g} (scaled)"
    )
    if result.identifiable:
        lines.append("identifiable combinations:")
        for c in result.identifiable:
            txt = f"  {c.label} = {c.value:.6g} +- {c.std_error:.3g}"
            if true is not None and all(k in true for k in c.exponents):
                tv = float(np.prod([float(true[k]) ** e for k, e in c.exponents.items()]))
                txt += f"  (true {tv:.6g}, {100 * (c.value - tv) / tv:+.3f}%)"
            lines.append(txt)
    if result.warnings:
        lines.append("warnings:")
        lines += [f"  - {msg}" for msg in result.warnings]
    return "\n".join(lines)
