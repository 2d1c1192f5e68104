"""Whether the residuals of a fit are white: a multivariate portmanteau test."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mbrax.types import Array


class Whiteness(NamedTuple):
    """A portmanteau test of whether residuals are white (see :func:`residual_whiteness`)."""

    statistic: float  # Q
    threshold: float  # the (1 - alpha) quantile of chi^2(dof)
    dof: int
    p_value: float  # P(chi^2(dof) >= Q)
    white: bool  # Q <= threshold: whiteness is not rejected at level alpha
    lags: int
    rank: int  # the number of residual components the test used (rank of the covariance)
    autocorrelation: np.ndarray  # [lags, D, D] R_k[i, j] = corr(e_t[i], e_{t-k}[j])


def residual_whiteness(
    residuals: Array,
    lags: int | None = None,
    alpha: float = 0.01,
    fitted: int = 0,
    rcond: float = 1e-10,
) -> Whiteness:
    """Test whether residuals e[T, D] (or e[T]) in time order are white: serially uncorrelated
    at lags 1..``lags`` (default min(10, T // 5)), cross-correlations between components
    included.

    The statistic is the multivariate portmanteau statistic of Hosking (1980),

        Q = T^2 sum_{k=1..h} tr(C_k^T C_0^-1 C_k C_0^-1) / (T - k),
        C_k = 1/T sum_{t=k+1..T} (e_t - mean)(e_{t-k} - mean)^T,

    which for D = 1 is T^2 sum_k r_k^2 / (T - k), the Ljung-Box statistic times T / (T + 2)
    (r_k the lag-k autocorrelation). For white residuals (independent, identically
    distributed) Q is asymptotically chi^2 with dof = r^2 h - ``fitted`` degrees of freedom,
    r the rank of C_0 (components with an eigenvalue of C_0 below ``rcond`` times the largest,
    e.g. a state that the noise does not reach, are left out). Whiteness is rejected when Q
    exceeds the (1 - ``alpha``) quantile: a false alarm with probability about alpha.

    ``fitted``: the number of parameters estimated from the same data, subtracted from the
    degrees of freedom (for time-series models, where fitting lowers Q by about that many).
    The default 0 is conservative: asymptotically, fitting only shrinks the residual
    autocorrelations (their covariance becomes the identity minus a projection), so the
    false-alarm rate stays at or below alpha.

    For the one-step residuals x_{t+1} - f(x_t, u_t; theta) of a fit, coloured residuals say
    the model misses some dynamics (an unmodelled friction, an actuator lag, a wrong
    integrator): what it misses carries over from one step to the next. The mean is removed
    first, so a constant offset is not detected here.
    """
    from scipy import stats

    e = np.asarray(residuals, np.float64)
    if e.ndim == 1:
        e = e[:, None]
    if e.ndim != 2:
        raise ValueError(f"residuals must have shape [T] or [T, D], got {e.shape}")
    t_len = e.shape[0]
    h = max(1, min(10, t_len // 5)) if lags is None else int(lags)
    if not 1 <= h < t_len - 1:
        raise ValueError(f"need 1 <= lags < T - 1 = {t_len - 1}, got {h}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if not np.all(np.isfinite(e)):
        raise ValueError("residuals must be finite")
    e = e - e.mean(axis=0)

    def cov(z, k):
        return z[k:].T @ z[: t_len - k] / t_len

    c0 = cov(e, 0)
    ev, vecs = np.linalg.eigh(c0)
    keep = ev > rcond * max(ev[-1], 0.0)
    rank = int(keep.sum())
    if rank == 0:
        raise ValueError("the residuals are constant: nothing to test")
    z = e @ (vecs[:, keep] / np.sqrt(ev[keep]))  # whitened: covariance I_rank at lag 0
    q = t_len**2 * sum(np.sum(cov(z, k) ** 2) / (t_len - k) for k in range(1, h + 1))
    dof = rank**2 * h - int(fitted)
    if dof < 1:
        raise ValueError(f"no degrees of freedom left: rank^2 lags - fitted = {dof}")
    threshold = float(stats.chi2.ppf(1.0 - alpha, dof))
    sd = np.sqrt(np.diag(c0))
    scale = np.where(sd > 0, 1.0 / np.where(sd > 0, sd, 1.0), 0.0)
    acf = np.stack([cov(e, k) * np.outer(scale, scale) for k in range(1, h + 1)])
    return Whiteness(
        statistic=float(q),
        threshold=threshold,
        dof=dof,
        p_value=float(stats.chi2.sf(q, dof)),
        white=bool(q <= threshold),
        lags=h,
        rank=rank,
        autocorrelation=acf,
    )
