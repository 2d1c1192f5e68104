"""A linear-Gaussian system shared by the estimation tests, and its exact batch posterior
(a helper module, not a conftest: the suite's own conftest is imported by that name)."""

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)


class LinearProblem:
    """x' = A x + B u + c + w, y = H x + v, x_0 ~ N(m0, P0), T measurements y_0..y_{T-1} after
    the actions u_0..u_{T-2} (a damped double integrator, position measured)."""

    def __init__(self, T=10, seed=0):
        dt = 0.1
        self.A = np.array([[1.0, dt], [-0.05, 0.97]])
        self.B = np.array([[0.5 * dt**2], [dt]])
        self.c = np.array([0.01, 0.0])
        self.H = np.array([[1.0, 0.0]])
        self.Q = np.diag([1e-3, 4e-3])
        self.R = np.array([[0.05**2]])
        self.m0 = np.array([0.5, -0.2])
        self.P0 = np.diag([0.1, 0.2])
        self.T = T
        rng = np.random.default_rng(seed)
        self.us = np.sin(np.arange(T - 1))[:, None]
        x = rng.multivariate_normal(self.m0, self.P0)
        ys = []
        for t in range(T):
            ys.append(self.H @ x + rng.multivariate_normal([0.0], self.R))
            if t < T - 1:
                x = (
                    self.A @ x
                    + self.B @ self.us[t]
                    + self.c
                    + rng.multivariate_normal([0, 0], self.Q)
                )
        self.ys = np.array(ys)

    def posterior(self):
        """The exact p(x_{0:T-1} | y_{0:T-1}) by conditioning the joint Gaussian (float64):
        means [T, S], marginal covariances [T, S, S] and their largest condition number."""
        A, S, T = self.A, 2, self.T
        mu = [self.m0]
        for t in range(T - 1):
            mu.append(A @ mu[-1] + self.B @ self.us[t] + self.c)
        mu = np.concatenate(mu)
        G = np.zeros((T * S, T * S))  # x - mu = G [x0 - m0, w_0, ..., w_{T-2}]
        for t in range(T):
            G[t * S : (t + 1) * S, :S] = np.linalg.matrix_power(A, t)
            for k in range(t):
                G[t * S : (t + 1) * S, (k + 1) * S : (k + 2) * S] = np.linalg.matrix_power(
                    A, t - 1 - k
                )
        cov_xi = np.kron(np.eye(T), self.Q)
        cov_xi[:S, :S] = self.P0
        Sx = G @ cov_xi @ G.T
        Hb = np.kron(np.eye(T), self.H)
        Sy = Hb @ Sx @ Hb.T + np.kron(np.eye(T), self.R)
        gain = np.linalg.solve(Sy, Hb @ Sx).T
        mean = mu + gain @ (self.ys.reshape(-1) - Hb @ mu)
        cov = Sx - gain @ Hb @ Sx
        covs = np.stack([cov[t * S : (t + 1) * S, t * S : (t + 1) * S] for t in range(T)])
        return mean.reshape(T, S), covs, max(np.linalg.cond(c) for c in covs)
