"""Regularised recursive least squares with exponential forgetting (5-10)–(5-18).

Per anchor, two linear-in-parameters profiles of the path variable η share one parametrization
h(η) (``uwb_ibe.protocol.bias``): the mean range error b̄(η) = hᵀθ_b̄ and its variance σ²(η) = hᵀθ_σ².
Each lap j brings a set B(j) of (η_k, e_k) pairs. For the mean (5-14)–(5-16):

    Φ(j) = λ̄ Φ(j−1) + H(j) H(j)ᵀ,     S(j) = λ̄ S(j−1) + H(j) (e(j) − H(j)ᵀ θ̄),
    θ(j) = Φ(j)⁻¹ S(j) + θ̄,           Φ(0) = Π₀⁻¹ = U Uᵀ,  S(0) = 0,

which without forgetting (λ̄ = 1) is exactly the batch solution of
min (θ − θ̄)ᵀ Π₀⁻¹ (θ − θ̄) + ‖e − Hᵀθ‖² over all laps. U holds the regressors of N_sub uniformly
spaced η (the thesis's "expected number of ranges per anchor per lap"). The variance is the same
filter on the squared residuals r = (e − Hᵀθ_b̄(j))² (5-18) with prior θ̄_σ² (large: 0.15²),
kept above ``variance_floor`` when evaluated.
"""
from __future__ import annotations

import numpy as np

from uwb_ibe.protocol.bias import BiasProfiles
from uwb_ibe.protocol.ranging import difference_rows, zero_mean_gauge

__all__ = ["RecursiveLeastSquares", "BiasProfileFilter", "DifferenceProfileFilter", "uniform_prior_weight",
           "solve_stacked"]


def uniform_prior_weight(parametrization, n_samples: int) -> np.ndarray:
    """Π₀⁻¹ = U Uᵀ (N_b, N_b) with U the regressors of n_samples uniform η in [0, L) (5-1-1)."""
    eta = (np.arange(n_samples) + 0.5) * (parametrization.path_length / n_samples)
    U = parametrization.regressors(eta)
    return U.T @ U


def solve_stacked(filters) -> None:
    """θ = Φ⁻¹ S + θ̄ (5-16) for every filter in one stacked LAPACK call (the per-matrix
    arithmetic of ``np.linalg.solve``, bit for bit; one call instead of one per filter)."""
    phi = np.stack([f.phi for f in filters])
    s = np.stack([f.s for f in filters])[:, :, None]
    theta = np.linalg.solve(phi, s)[:, :, 0]
    for f, t in zip(filters, theta):
        f.theta = t + f.prior_mean


def unit_coefficients(parametrization) -> np.ndarray:
    """θ (N_b,) of the constant profile 1 (all ones for piece-wise linear, e₁ for Fourier)."""
    p = parametrization
    eta = np.linspace(0.0, p.path_length, 4 * p.n_basis, endpoint=False)
    H = p.regressors(eta)
    return np.linalg.lstsq(H, np.ones(eta.size), rcond=None)[0]


class RecursiveLeastSquares:
    """One profile θ (N_b,) of one anchor: (5-15)/(5-16).

    State: ``phi`` Φ (N_b, N_b), ``s`` S (N_b,), ``theta`` θ (N_b,); ``prior_mean`` θ̄ and
    ``forgetting`` λ̄ are fixed. ``update(H, y)`` with H (M, N_b) regressor rows and targets y (M,).
    """

    def __init__(self, prior_weight, prior_mean, forgetting: float = 0.9):
        self.prior_weight = np.array(prior_weight, dtype=np.float64)
        n = self.prior_weight.shape[0]
        self.prior_mean = np.broadcast_to(np.asarray(prior_mean, dtype=np.float64), (n,)).copy()
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting factor must be in (0, 1], got {forgetting}")
        self.forgetting = float(forgetting)
        self.phi = self.prior_weight.copy()
        self.s = np.zeros(n)
        self.theta = self.prior_mean.copy()

    def update(self, H, y) -> np.ndarray:
        """One lap: H (M, N_b), y (M,); returns the new θ (5-16)."""
        self.accumulate(H, y)
        self.theta = np.linalg.solve(self.phi, self.s) + self.prior_mean
        return self.theta

    def accumulate(self, H, y) -> None:
        """Φ and S of one lap (5-14), (5-15), without solving for θ: ``solve_stacked`` then
        solves many filters' systems in one call (what ``update`` does for one)."""
        H = np.asarray(H, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        lam = self.forgetting
        self.phi = lam * self.phi + H.T @ H
        self.s = lam * self.s + H.T @ (y - H @ self.prior_mean)

    def state(self) -> dict:
        return {"phi": self.phi.copy(), "s": self.s.copy(), "theta": self.theta.copy()}

    def checked_state(self, state: dict):
        """(Φ, S, θ) of a state dict after checking it fits this filter (ValueError if not)."""
        try:
            phi, s, theta = (np.asarray(state[k], dtype=np.float64) for k in ("phi", "s", "theta"))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"RLS state is incomplete or not numeric: {exc!r}") from None
        n = self.prior_weight.shape[0]
        if phi.shape != (n, n) or s.shape != (n,) or theta.shape != (n,):
            raise ValueError(f"RLS state shapes {phi.shape}, {s.shape}, {theta.shape} do not fit N_b = {n}")
        if not (np.all(np.isfinite(phi)) and np.all(np.isfinite(s)) and np.all(np.isfinite(theta))):
            raise ValueError("RLS state holds non-finite values")
        return phi, s, theta

    def load_state(self, state: dict) -> None:
        self.phi, self.s, self.theta = self.checked_state(state)


class BiasProfileFilter:
    """Mean and variance RLS filters for every anchor: the server's learned θ.

    parametrization: uwb_ibe.protocol.bias parametrization; n_anchors A; forgetting λ̄ (0.9);
    prior_variance θ̄_σ² (0.15² m²); n_prior_samples N_sub for Π₀⁻¹; variance_floor (m²).
    ``update(anchor, eta, error)`` takes one lap's range errors (arrays of equal length M) with
    their anchors and path variables and returns the new BiasProfiles.
    """

    def __init__(self, parametrization, n_anchors: int, forgetting: float = 0.9,
                 prior_variance: float = 0.15 ** 2, n_prior_samples: int = 429,
                 variance_floor: float = 1e-4):
        self.parametrization = parametrization
        self.n_anchors = int(n_anchors)
        self.variance_floor = float(variance_floor)
        W = uniform_prior_weight(parametrization, n_prior_samples)
        unit = unit_coefficients(parametrization)
        self.mean = [RecursiveLeastSquares(W, 0.0, forgetting) for _ in range(self.n_anchors)]
        self.var = [RecursiveLeastSquares(W, prior_variance * unit, forgetting) for _ in range(self.n_anchors)]
        self.iterations = 0

    def update(self, anchor, eta, error, squared_residual=None, reference=None) -> BiasProfiles:
        """One lap's range-error set B(j): anchor (M,) int, eta (M,) m, error (M,) m.
        squared_residual (M,) m²: the variance filter's targets, if not (e − Hᵀθ_b̄(j))² (5-18).
        reference: two-way ranges only (None, or every row TWR); differences take
        ``DifferenceProfileFilter``."""
        if reference is not None and np.any(np.asarray(reference) >= 0):
            raise ValueError("BiasProfileFilter learns from two-way ranges; TDOA differences take DifferenceProfileFilter")
        anchor = np.asarray(anchor)
        eta = np.asarray(eta, dtype=np.float64)
        error = np.asarray(error, dtype=np.float64)
        # the ranges grouped by anchor once (a stable sort: each anchor's rows a slice, in order)
        order = np.argsort(anchor, kind="stable")
        bounds = np.searchsorted(anchor[order], np.arange(self.n_anchors + 1))
        regressors = self.parametrization.regressors(eta[order])   # (M, N_b), once for every anchor
        error = error[order]
        if squared_residual is not None:
            squared_residual = np.asarray(squared_residual, dtype=np.float64)[order]
        rows = [slice(bounds[a], bounds[a + 1]) for a in range(self.n_anchors)]
        for a, sel in enumerate(rows):
            self.mean[a].accumulate(regressors[sel], error[sel])
        solve_stacked(self.mean)   # every anchor's θ_b̄(j) first: the variance targets need it
        for a, sel in enumerate(rows):
            H = regressors[sel]
            if squared_residual is None:
                residual = error[sel] - H @ self.mean[a].theta
                target = residual * residual  # (5-17), (5-18)
            else:
                target = squared_residual[sel]
            self.var[a].accumulate(H, target)
        solve_stacked(self.var)
        self.iterations += 1
        return self.profiles()

    def profiles(self) -> BiasProfiles:
        """The current θ as BiasProfiles (the variance floored when evaluated)."""
        return BiasProfiles(self.parametrization,
                            np.stack([f.theta for f in self.mean]),
                            np.stack([f.theta for f in self.var]),
                            variance_floor=self.variance_floor)

    def state(self) -> dict:
        return {"iterations": self.iterations,
                "mean": [f.state() for f in self.mean],
                "var": [f.state() for f in self.var]}

    def restore(self, state: dict) -> None:
        """Go back to a ``state()`` this filter produced (unchecked: ``load_state`` for stored ones)."""
        for f, st in zip(self.mean + self.var, state["mean"] + state["var"]):
            f.phi, f.s, f.theta = st["phi"], st["s"], st["theta"]
        self.iterations = state["iterations"]

    def load_state(self, state: dict) -> None:
        """Restore a ``state()``; all or nothing (a bad state raises ValueError and changes nothing)."""
        try:
            means, variances, iterations = state["mean"], state["var"], int(state["iterations"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bias filter state is incomplete: {exc!r}") from None
        if len(means) != self.n_anchors or len(variances) != self.n_anchors:
            raise ValueError(f"RLS state has {len(means)} anchors, the session has {self.n_anchors}")
        checked = [(f, f.checked_state(s)) for f, s in zip(self.mean + self.var, list(means) + list(variances))]
        for f, (phi, s, theta) in checked:
            f.phi, f.s, f.theta = phi, s, theta
        self.iterations = iterations


class DifferenceProfileFilter:
    """``BiasProfileFilter`` for TDOA range differences: the mean and variance profiles of every
    anchor learned jointly from errors of differences (``uwb_ibe.protocol.ranging``).

    The error of a difference of anchors B and A at η is e = b̄_B(η) − b̄_A(η) + noise, so the
    mean filter is one ``RecursiveLeastSquares`` over all anchors' stacked coefficients vec(θ_b̄)
    (A·N_b,) with the regressor rows of ``difference_rows``, each anchor's prior Π₀⁻¹ = UᵀU as in
    (5-14)–(5-16) (block diagonal). A profile common to every anchor cancels in every row; the
    prior, centred on zero for every anchor, fixes that gauge: the solution's profiles sum to zero
    at every coefficient (``zero_mean_gauge``; exact, with forgetting too, because the data part of
    Φ and S is blind to the common direction). The variance filter takes the squared residuals
    (e − (b̄_B − b̄_A))² (5-18) with rows h(η) in both anchors' blocks, σ²_B + σ²_A, the anchors'
    profiles independent; its prior is θ̄_σ² for every anchor. Same interface as BiasProfileFilter,
    with the rows' ``reference`` anchors an argument of ``update``.
    """

    def __init__(self, parametrization, n_anchors: int, forgetting: float = 0.9,
                 prior_variance: float = 0.15 ** 2, n_prior_samples: int = 429,
                 variance_floor: float = 1e-4):
        self.parametrization = parametrization
        self.n_anchors = int(n_anchors)
        self.variance_floor = float(variance_floor)
        W = np.kron(np.eye(self.n_anchors), uniform_prior_weight(parametrization, n_prior_samples))
        unit = unit_coefficients(parametrization)
        self.mean = RecursiveLeastSquares(W, 0.0, forgetting)
        self.var = RecursiveLeastSquares(W, np.tile(prior_variance * unit, self.n_anchors), forgetting)
        self.iterations = 0

    def update(self, anchor, eta, error, squared_residual=None, reference=None) -> BiasProfiles:
        """One lap's errors of differences: anchor (M,) B, eta (M,) m, error (M,) m, reference (M,)
        A (every row a difference); squared_residual (M,) m²: the variance targets, if not the
        squared residuals of the new mean."""
        if reference is None or np.any(np.asarray(reference) < 0):
            raise ValueError("DifferenceProfileFilter.update needs the reference anchor of every row (TDOA)")
        error = np.asarray(error, dtype=np.float64)
        H = self.parametrization.regressors(np.asarray(eta, dtype=np.float64))
        rows = difference_rows(H, anchor, reference, self.n_anchors)
        self.mean.update(rows, error)
        if squared_residual is None:
            residual = error - rows @ self.mean.theta
            target = residual * residual
        else:
            target = np.asarray(squared_residual, dtype=np.float64)
        self.var.update(difference_rows(H, anchor, reference, self.n_anchors, reference_sign=1.0), target)
        self.iterations += 1
        return self.profiles()

    def profiles(self) -> BiasProfiles:
        """The current θ as BiasProfiles, the mean in the zero-mean gauge (variance floored when evaluated)."""
        nb = self.parametrization.n_basis
        return BiasProfiles(self.parametrization, zero_mean_gauge(self.mean.theta.reshape(self.n_anchors, nb)),
                            self.var.theta.reshape(self.n_anchors, nb), variance_floor=self.variance_floor)

    def state(self) -> dict:
        return {"iterations": self.iterations, "tdoa": True, "mean": self.mean.state(), "var": self.var.state()}

    def restore(self, state: dict) -> None:
        """Go back to a ``state()`` this filter produced (unchecked: ``load_state`` for stored ones)."""
        for f, st in ((self.mean, state["mean"]), (self.var, state["var"])):
            f.phi, f.s, f.theta = st["phi"], st["s"], st["theta"]
        self.iterations = state["iterations"]

    def load_state(self, state: dict) -> None:
        """Restore a ``state()``; all or nothing (ValueError for a state that does not fit)."""
        try:
            if not state.get("tdoa"):
                raise ValueError("the stored filter is a two-way ranging one, the session is TDOA")
            mean, var, iterations = state["mean"], state["var"], int(state["iterations"])
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"bias filter state is incomplete: {exc!r}") from None
        checked = [(f, f.checked_state(s)) for f, s in ((self.mean, mean), (self.var, var))]
        for f, (phi, s, theta) in checked:
            f.phi, f.s, f.theta = phi, s, theta
        self.iterations = iterations
