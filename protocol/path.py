"""The reference path σ: a closed quintic spline through waypoints, by arc length η.

Both processes must compute the path variable η of a position identically (the vehicle to look up
its bias profile, the server to file range errors along the path), so the path lives here.

The spline is built by scipy (``make_interp_spline``, k = 5, periodic) in a chord-length
parameter u; its piecewise-polynomial coefficients are then evaluated by small vectorised
routines, because the online estimator asks for the closest point of ~20 positions 200 times a
second and scipy's per-call overhead would dominate there.

Conventions: positions in metres, (M, 3) arrays; η ∈ [0, L) in metres, L = ``length``.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
from math import factorial
from typing import NamedTuple

import numpy as np
from numba import njit
from scipy.interpolate import CubicHermiteSpline, make_interp_spline
from scipy.spatial import cKDTree

__all__ = ["ReferencePath", "ClosestPoint", "PathTables", "frame_into", "track_local"]


@dataclass(frozen=True)
class ClosestPoint:
    """Result of the closest-point projection (2-3)/(2-4) of M positions.

    eta: (M,) path variable of the closest point, m, in [0, L).
    foot: (M, 3) the closest point σ(λ*) on the path, m.
    tangent: (M, 3) unit tangent t at the foot.
    offset: (M, 3) p − σ(λ*), the transversal error vector (orthogonal to the tangent), m.
    distance: (M,) ξ = ‖p − σ(λ*)‖ (3-10), m.
    """

    eta: np.ndarray
    foot: np.ndarray
    tangent: np.ndarray
    offset: np.ndarray
    distance: np.ndarray


def _piecewise_coefficients(spline, breaks: np.ndarray) -> np.ndarray:
    """Local Taylor coefficients of a scipy BSpline on each piece.

    Returns c with shape (k+1, P, D): on piece i, s(u) = Σ_m c[m, i] (u − breaks[i])^m.
    """
    k = spline.k
    return np.stack([spline(breaks[:-1], nu=m) / factorial(m) for m in range(k + 1)])


class PathTables(NamedTuple):
    """The path's constant tables as the compiled kernels take them (``ReferencePath.compiled_tables``).

    table (S, 10): the samples' rows [σ_i m, t_i, κn_i 1/m, η_i m], spaced ``step`` m in η;
    padded_points (S + 2 pad, 3) m and padded_sq (S + 2 pad,) m²: the samples and their squared
    norms padded by ``pad`` samples at both ends (a local window is a slice); frames (S, 12):
    [t, n, b, κn] per sample; length: L m; ueta_coef (4, P'), ueta_x (P' + 1,): the cubic
    Hermite pieces of u(η); coef (6, P, 3), breaks (P + 1,): the quintic pieces of σ(u);
    u_period: the chord parameter's period."""

    table: np.ndarray
    padded_points: np.ndarray
    padded_sq: np.ndarray
    pad: int
    step: float
    length: float
    frames: np.ndarray
    ueta_coef: np.ndarray
    ueta_x: np.ndarray
    coef: np.ndarray
    breaks: np.ndarray
    u_period: float


class ReferencePath:
    """Closed quintic spline through ``waypoints`` with arc-length parametrisation.

    Parameters
    ----------
    waypoints : (N, 3) array, m, N >= 4. The path is closed: the last waypoint joins the first.
    grid_spacing : float, m. Spacing of the precomputed samples used to seed the closest-point
        search (the result is then refined by Newton's method to far below 1 mm).

    Attributes
    ----------
    length : float, L = η_max, the arc length of one lap, m.
    """

    def __init__(self, waypoints, grid_spacing: float = 0.01):
        pts = np.asarray(waypoints, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 4:
            raise ValueError(f"waypoints must be an (N, 3) array with N >= 4, got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("waypoints must be finite")
        closed = np.vstack([pts, pts[:1]])
        chord = np.linalg.norm(np.diff(closed, axis=0), axis=1)
        if np.any(chord < 1e-6):
            raise ValueError("consecutive waypoints must differ (a repeated waypoint was given)")
        u_knots = np.concatenate([[0.0], np.cumsum(chord)])
        spline = make_interp_spline(u_knots, closed, k=5, bc_type="periodic")
        self.waypoints = pts
        self._u_breaks = u_knots
        self._u_period = float(u_knots[-1])
        self._coef = _piecewise_coefficients(spline, u_knots)  # (6, P, 3)

        # Arc length η(u) on a fine uniform u-grid by Gauss–Legendre quadrature, then a cubic
        # Hermite interpolant (derivative ‖σ'(u)‖ known exactly) for η(u) and for u(η).
        n_grid = max(64, int(np.ceil(self._u_period / grid_spacing)))
        u_grid = np.linspace(0.0, self._u_period, n_grid + 1)
        nodes, weights = np.polynomial.legendre.leggauss(8)
        h = u_grid[1] - u_grid[0]
        mid = 0.5 * (u_grid[:-1] + u_grid[1:])
        speed_nodes = self._speed(mid[:, None] + 0.5 * h * nodes[None, :])
        seg = 0.5 * h * (speed_nodes @ weights)
        eta_grid = np.concatenate([[0.0], np.cumsum(seg)])
        speed_grid = self._speed(u_grid)
        self.length = float(eta_grid[-1])
        self._eta_of_u = CubicHermiteSpline(u_grid, eta_grid, speed_grid)
        self._u_of_eta = CubicHermiteSpline(eta_grid, u_grid, 1.0 / speed_grid)
        # Hermite tables as raw arrays for the fast path.
        self._eta_coef = self._eta_of_u.c  # (4, n_grid)
        self._eta_x = self._eta_of_u.x
        self._ueta_coef = self._u_of_eta.c
        self._ueta_x = self._u_of_eta.x
        # Seed samples for the closest-point search, uniform in η.
        self._grid_step_eta = self.length / n_grid
        self._grid_u = self._u_from_eta(np.arange(n_grid) * self._grid_step_eta)
        self._grid_eta = np.arange(n_grid) * self._grid_step_eta
        _, d1, d2 = self._eval_all(self._grid_u)
        self._grid_points = self._eval(self._grid_u, 0)
        t_grid, n_grid_, b_grid, kn_grid = self._frames_from_derivatives(d1, d2)
        # (S, 12) rows [t, n, b, κn] for the controller's one-point frame lookup
        self._grid_frames = np.hstack([t_grid, n_grid_, b_grid, kn_grid])
        self._grid_sq = (self._grid_points * self._grid_points).sum(1)
        self._grid_table = np.hstack([self._grid_points, t_grid, kn_grid, self._grid_eta[:, None]])
        # the samples padded by 2 m (or one lap) at both ends: a local window is then a slice
        self._pad = min(int(np.ceil(2.0 / self._grid_step_eta)), n_grid)
        pad_idx = np.arange(-self._pad, n_grid + self._pad) % n_grid
        self._padded_points = self._grid_points[pad_idx]
        self._padded_sq = self._grid_sq[pad_idx]
        self._tree = None  # cKDTree of the samples, for the global search (_coarse_global)
        self._tables = PathTables(self._grid_table, self._padded_points, self._padded_sq, self._pad,
                                  self._grid_step_eta, self.length, self._grid_frames, self._ueta_coef, self._ueta_x,
                                  self._coef, self._u_breaks, self._u_period)

    def compiled_tables(self) -> PathTables:
        """The constant tables of the compiled kernels (``PathTables``; never written)."""
        return self._tables

    # ------------------------------------------------------------------ low-level evaluation
    def _eval(self, u, nu: int = 0) -> np.ndarray:
        """σ^(nu)(u), u (M,) chord parameter (wrapped), returns (M, 3)."""
        u = np.mod(u, self._u_period)
        idx = np.clip(np.searchsorted(self._u_breaks, u, side="right") - 1, 0, self._coef.shape[1] - 1)
        x = (u - self._u_breaks[idx])[:, None]
        c = self._coef[:, idx]  # (6, M, 3)
        k = c.shape[0] - 1
        out = np.zeros((u.shape[0], 3))
        for m in range(k, nu - 1, -1):
            coeff = factorial(m) // factorial(m - nu)
            out = out * x + coeff * c[m]
        return out

    def _eval_all(self, u):
        """σ, σ', σ'' at u (M,), each (M, 3), sharing the piece lookup (compiled: ``eval_quintic``)."""
        u = np.mod(np.asarray(u, dtype=np.float64).reshape(-1), self._u_period)
        idx = np.clip(np.searchsorted(self._u_breaks, u, side="right") - 1, 0, self._coef.shape[1] - 1)
        out = np.empty((3, u.shape[0], 3))
        eval_quintic(self._coef, self._u_breaks, u, idx, out)
        return out[0], out[1], out[2]

    def _speed(self, u) -> np.ndarray:
        """‖dσ/du‖, u of any shape."""
        u = np.asarray(u, dtype=np.float64)
        return np.linalg.norm(self._eval(u.ravel(), 1), axis=1).reshape(u.shape)

    @staticmethod
    def _hermite(coef, x_breaks, x):
        idx = np.clip(np.searchsorted(x_breaks, x, side="right") - 1, 0, coef.shape[1] - 1)
        d = x - x_breaks[idx]
        c = coef[:, idx]
        return ((c[0] * d + c[1]) * d + c[2]) * d + c[3]

    def _eta_from_u(self, u) -> np.ndarray:
        return self._hermite(self._eta_coef, self._eta_x, np.mod(u, self._u_period))

    def _u_from_eta(self, eta) -> np.ndarray:
        return self._hermite(self._ueta_coef, self._ueta_x, np.mod(eta, self.length))

    # ------------------------------------------------------------------ public API
    def wrap(self, eta) -> np.ndarray:
        """η modulo the lap length L, into [0, L)."""
        return np.mod(eta, self.length)

    def position(self, eta) -> np.ndarray:
        """σ at path variables eta (M,) m → (M, 3) m."""
        eta = np.atleast_1d(np.asarray(eta, dtype=np.float64))
        return self._eval(self._u_from_eta(eta), 0)

    def position_at(self, eta: float) -> np.ndarray:
        """σ at ONE path variable (m) → (3,) m: ``position`` on scalars, compiled
        (``position_one``), the same arithmetic bit for bit (the runner's sanity check asks for
        one point every 20 periods, where numpy's per-call cost is most of the answer)."""
        out = np.empty(3)
        position_one(self._ueta_coef, self._ueta_x, self._coef, self._u_breaks, self._u_period, self.length,
                     float(eta), out)
        return out

    def frame_at(self, eta: float) -> np.ndarray:
        """Frenet–Serret frame at one path variable, fast: (12,) = [t, n, b, κn] linearly
        interpolated between the two neighbouring samples (not renormalised: the samples are
        ~1 cm apart, so the error is O(κ² h²) ≈ 1e-5); compiled: ``frame_into``."""
        out = np.empty(12)
        frame_into(self._grid_frames, self._grid_step_eta, self.length, float(eta), out)
        return out

    def frames_exact(self, eta):
        """Frenet–Serret frames along the path (appendix D) from the spline's derivatives.

        eta: (M,) m. Returns (tangent, normal, binormal, curvature_vector), each (M, 3):
        t = dσ/dη, κn = dt/dη (1/m, well defined also where κ → 0), n = κn/κ, b = t × n.
        Where κ < 1e-9 the normal is taken orthogonal to t in the plane of t and e_z.
        """
        eta = np.atleast_1d(np.asarray(eta, dtype=np.float64))
        _, d1, d2 = self._eval_all(self._u_from_eta(eta))
        return self._frames_from_derivatives(d1, d2)

    @staticmethod
    def _frames_from_derivatives(d1, d2):
        speed2 = np.einsum("ij,ij->i", d1, d1)
        speed = np.sqrt(speed2)
        t = d1 / speed[:, None]
        kappa_n = (d2 - np.einsum("ij,ij->i", d2, t)[:, None] * t) / speed2[:, None]
        kappa = np.linalg.norm(kappa_n, axis=1)
        fallback = np.cross(np.cross(t, [0.0, 0.0, 1.0]), t)
        fb_norm = np.linalg.norm(fallback, axis=1)
        fallback = np.where(fb_norm[:, None] > 1e-9, fallback / np.maximum(fb_norm, 1e-12)[:, None], [1.0, 0.0, 0.0])
        n = np.where(kappa[:, None] > 1e-9, kappa_n / np.maximum(kappa, 1e-300)[:, None], fallback)
        b = np.cross(t, n)
        return t, n, b, kappa_n

    def closest(self, points, eta_guess=None, window: float = 1.0) -> ClosestPoint:
        """Closest point (2-3) and its path variable (2-4), vectorised over M positions.

        points: (M, 3) or (3,) m.
        eta_guess: None for a global search over the whole lap, or a scalar / (M,) array of path
            variables near which to search (±``window`` m): the fast path for a vehicle whose
            previous η is known.

        Method: the nearest of the samples σ(η_i) (spacing ~1 cm, uniform in η), then one Newton
        step of (σ(η) − p)·σ'(η) = 0 on the local second-order model σ(η_i + δ) ≈ σ_i + t_i δ +
        ½ κn_i δ² (in arc length t·t = 1 and t·κn = 0, so the step is δ = r·t / (1 − r·κn) with
        r = p − σ_i). The error is far below 1 mm (tested against brute force); the global search
        adds an exact Newton step on the spline itself.
        """
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        if eta_guess is None:
            idx = self._coarse_global(p)
        else:
            idx = self._coarse_local(p, eta_guess, window)
        row = self._grid_table[idx]  # (M, 10): σ_i, t_i, κn_i, η_i
        g, t, kn = row[:, 0:3], row[:, 3:6], row[:, 6:9]
        r = p - g
        delta = (r * t).sum(1) / np.maximum(1.0 - (r * kn).sum(1), 0.1)
        lim = self._grid_step_eta
        delta = np.minimum(np.maximum(delta, -lim), lim)
        eta = row[:, 9] + delta
        if eta_guess is None:
            eta, foot, t = self._newton_exact(p, eta)
        else:
            d = delta[:, None]
            foot = g + d * (t + 0.5 * d * kn)
            t = t + d * kn
            t = t / np.sqrt((t * t).sum(1))[:, None]
        off = p - foot
        return ClosestPoint(
            eta=np.mod(eta, self.length),
            foot=foot,
            tangent=t,
            offset=off,
            distance=np.sqrt((off * off).sum(1)),
        )

    def track(self, point, eta_guess: float):
        """Closest point of ONE position near a known path variable — the 200 Hz fast path.

        point: (3,) m; eta_guess: m, e.g. the previous step's η. Newton steps of the local model
        of :meth:`closest` from sample to sample (``track_local``, compiled: a vehicle moves
        < 1 cm per step, so one or two steps do); falls back to :meth:`closest` with a ±0.5 m
        window if it has not settled within 4 steps (``closest_one``).
        Returns (eta m, offset (3,) = p − σ(λ*) m, tangent (3,)).
        """
        out = np.empty(7)
        track_one(self._grid_table, self._padded_points, self._padded_sq, self._pad, self.half_window(0.5),
                  self._grid_step_eta, self.length, float(point[0]), float(point[1]), float(point[2]),
                  float(eta_guess), out)
        return float(out[0]), out[1:4], out[4:7]

    def half_window(self, window: float) -> int:
        """Samples on each side of a ±window m search (at most the padding)."""
        return min(int(np.ceil(window / self._grid_step_eta)), self._pad)

    def closest_one(self, point, eta_guess: float, window: float = 0.5):
        """``closest(point, eta_guess, window)`` of ONE point (3,) m, compiled
        (``closest_local_one``): (eta m, offset p − foot (3,) m, unit tangent (3,)), equal to
        ``closest``'s to rounding (its distances are a matrix product there)."""
        out = np.empty(7)
        closest_local_one(self._padded_points, self._padded_sq, self._grid_table, self._pad, self.half_window(window),
                          self._grid_step_eta, self.length, float(point[0]), float(point[1]), float(point[2]),
                          float(eta_guess), out)
        return float(out[0]), out[1:4], out[4:7]

    def path_variable_near(self, points, eta_guess: float, window: float = 0.5) -> np.ndarray:
        """η of a few positions (M, 3) m near one path variable: ``closest(points, eta_guess,
        window).eta`` (the nearest sample within ±window m, then the local Newton step), compiled
        (``local_path_variable``): the vehicle asks for the 7 sigma points of every range."""
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        half = self.half_window(window)
        out = np.empty(p.shape[0])
        local_path_variable(self._padded_points, self._padded_sq, self._grid_table, self._pad, half,
                            self._grid_step_eta, self.length, p, float(eta_guess), out)
        return out

    def _newton_exact(self, p, eta):
        """One Newton step on the exact spline from η (M,); returns (η, σ(η), t(η))."""
        u = self._u_from_eta(eta)
        s0, s1, s2 = self._eval_all(u)
        r = s0 - p
        f = (r * s1).sum(1)
        df = (s1 * s1).sum(1) + (r * s2).sum(1)
        u = u - f / np.maximum(df, 1e-12)
        s0, s1, _ = self._eval_all(u)
        return self._eta_from_u(u), s0, s1 / np.sqrt((s1 * s1).sum(1))[:, None]

    def path_variable(self, points, eta_guess=None) -> np.ndarray:
        """η (2-3)/(2-4) of positions (M, 3) → (M,) m. See :meth:`closest`."""
        return self.closest(points, eta_guess).eta

    def _coarse_global(self, p) -> np.ndarray:
        """Index of the nearest sample of the whole lap for each point (M, 3): a k-d tree of the
        samples (scipy's cKDTree, built on first use), O(log S) per point instead of a pass over
        all S samples."""
        if self._tree is None:
            self._tree = cKDTree(self._grid_points)
        return self._tree.query(p)[1].astype(np.int64)

    def _coarse_local(self, p, eta_guess, window) -> np.ndarray:
        """Index of the nearest sample within ±window m of eta_guess (scalar: one window shared
        by all points, a slice of the padded sample table searched with one matrix product;
        (M,): a window per point)."""
        n = self._grid_points.shape[0]
        half = self.half_window(window)
        guess = np.asarray(eta_guess, dtype=np.float64)
        if guess.ndim == 0:
            centre = int((float(guess) % self.length) / self._grid_step_eta) % n
            lo = centre + self._pad - half  # index into the padded table
            cand = self._padded_points[lo:lo + 2 * half + 1]
            d2 = self._padded_sq[lo:lo + 2 * half + 1] - 2.0 * (p @ cand.T)
            return (d2.argmin(1) + (lo - self._pad)) % n
        offsets = np.arange(-half, half + 1)
        centre = (np.mod(guess, self.length) * (1.0 / self._grid_step_eta)).astype(np.int64)
        idx = (centre[:, None] + offsets[None, :]) % n  # (M, W)
        d = self._grid_points[idx] - p[:, None, :]  # (M, W, 3)
        d2 = (d * d).sum(2)
        return idx[np.arange(p.shape[0]), d2.argmin(1)]


@njit(cache=True)
def _piece(breaks, x, n_pieces):
    """``clip(searchsorted(breaks, x, side="right") − 1, 0, n_pieces − 1)`` of one x."""
    i = np.searchsorted(breaks, x, side="right") - 1
    return min(max(i, 0), n_pieces - 1)


@njit(cache=True)
def position_one(ueta_coef, ueta_x, coef, breaks, u_period, length, eta, out):
    """σ at one η (m) into out (3,) m: the chord parameter u(η) from
    the cubic Hermite pieces ueta_coef (4, P') on ueta_x, then σ(u) from the quintic pieces coef
    (6, P, 3) on breaks (Horner, as ``ReferencePath.position``)."""
    e = eta % length
    j = _piece(ueta_x, e, ueta_coef.shape[1])
    d = e - ueta_x[j]
    u = ((ueta_coef[0, j] * d + ueta_coef[1, j]) * d + ueta_coef[2, j]) * d + ueta_coef[3, j]
    u = u % u_period
    i = _piece(breaks, u, coef.shape[1])
    x = u - breaks[i]
    for k in range(3):
        acc = 0.0
        for m in range(coef.shape[0] - 1, -1, -1):
            acc = acc * x + coef[m, i, k]
        out[k] = acc


@njit(cache=True)
def eval_quintic(coef, breaks, u, piece, out):
    """σ, σ', σ'' (out[0], out[1], out[2], each (M, 3)) of the quintic pieces coef (6, P, 3)
    (coefficients of x⁰…x⁵, x = u − breaks[piece]) at u (M,) in the pieces piece (M,), by Horner."""
    for m in range(u.shape[0]):
        i = piece[m]
        x = u[m] - breaks[i]
        for d in range(3):
            c0, c1, c2, c3, c4, c5 = (coef[0, i, d], coef[1, i, d], coef[2, i, d], coef[3, i, d], coef[4, i, d],
                                      coef[5, i, d])
            out[0, m, d] = ((((c5 * x + c4) * x + c3) * x + c2) * x + c1) * x + c0
            out[1, m, d] = (((5 * c5 * x + 4 * c4) * x + 3 * c3) * x + 2 * c2) * x + c1
            out[2, m, d] = ((20 * c5 * x + 12 * c4) * x + 6 * c3) * x + 2 * c2


@njit(cache=True)
def frame_into(frames, step, length, eta, out):
    """``ReferencePath.frame_at``: [t, n, b, κn] (12,) at η (m), linear between the samples of
    frames (S, 12) spaced step m apart, into out."""
    x = (eta % length) / step
    i0 = int(x)
    w = x - i0
    n = frames.shape[0]
    a, b = i0 % n, (i0 + 1) % n
    for k in range(12):
        out[k] = frames[a, k] * (1.0 - w) + frames[b, k] * w


@njit(cache=True)
def track_local(table, h, length, px, py, pz, eta_guess, out):
    """``ReferencePath.track`` on the sample table (S, 10) rows [σ_i, t_i, κn_i, η_i] spaced h m:
    up to 4 Newton steps δ = r·t / (1 − r·κn) of the local model from the nearest sample.
    Writes out (7,) = (η m, p − σ (3,) m, unit tangent (3,)) and returns True once a step stays
    within ±h; False if it has not settled (the caller falls back to the windowed search)."""
    n = table.shape[0]
    eta = eta_guess % length
    for _ in range(4):
        i = int(eta / h + 0.5) % n
        gx, gy, gz = table[i, 0], table[i, 1], table[i, 2]
        tx, ty, tz = table[i, 3], table[i, 4], table[i, 5]
        kx, ky, kz = table[i, 6], table[i, 7], table[i, 8]
        ei = table[i, 9]
        rx, ry, rz = px - gx, py - gy, pz - gz
        delta = (rx * tx + ry * ty + rz * tz) / max(1.0 - (rx * kx + ry * ky + rz * kz), 0.1)
        if -h <= delta <= h:
            fx = gx + delta * (tx + 0.5 * delta * kx)
            fy = gy + delta * (ty + 0.5 * delta * ky)
            fz = gz + delta * (tz + 0.5 * delta * kz)
            ux, uy, uz = tx + delta * kx, ty + delta * ky, tz + delta * kz
            un = (ux * ux + uy * uy + uz * uz) ** -0.5
            out[0] = (ei + delta) % length
            out[1], out[2], out[3] = px - fx, py - fy, pz - fz
            out[4], out[5], out[6] = ux * un, uy * un, uz * un
            return True
        eta = (ei + max(min(delta, 0.5), -0.5)) % length
    return False


@njit(cache=True)
def _nearest_sample(padded_points, padded_sq, n, pad, lo, half, px, py, pz):
    """Index (into the S samples) of the sample of least distance to (px, py, pz) among the
    2 half + 1 padded samples from ``lo`` (distances as ‖g‖² − 2 p·g: the same order)."""
    best, best_k = np.inf, 0
    for k in range(2 * half + 1):
        c = lo + k
        d2 = padded_sq[c] - 2.0 * (px * padded_points[c, 0] + py * padded_points[c, 1] + pz * padded_points[c, 2])
        if d2 < best:
            best, best_k = d2, k
    return (best_k + lo - pad) % n


@njit(cache=True)
def local_path_variable(padded_points, padded_sq, table, pad, half, step, length, points, eta_guess, out):
    """``ReferencePath.closest(points, eta_guess, window).eta`` for a scalar guess: for each point
    (M, 3) the sample of least distance within ±half samples of the guess's (searched in the
    table of samples padded by ``pad`` at both ends, (S + 2 pad, 3), and their squared norms),
    then one Newton step δ = r·t / (1 − r·κn) of the local model, clipped to ±step; η into out
    (M,) m, in [0, L)."""
    n = table.shape[0]
    centre = int((eta_guess % length) / step) % n
    lo = centre + pad - half
    for m in range(points.shape[0]):
        px, py, pz = points[m, 0], points[m, 1], points[m, 2]
        i = _nearest_sample(padded_points, padded_sq, n, pad, lo, half, px, py, pz)
        rx, ry, rz = px - table[i, 0], py - table[i, 1], pz - table[i, 2]
        delta = (rx * table[i, 3] + ry * table[i, 4] + rz * table[i, 5]) / max(
            1.0 - (rx * table[i, 6] + ry * table[i, 7] + rz * table[i, 8]), 0.1)
        delta = min(max(delta, -step), step)
        out[m] = (table[i, 9] + delta) % length


@njit(cache=True)
def closest_local_one(padded_points, padded_sq, table, pad, half, step, length, px, py, pz, eta_guess, out):
    """``ReferencePath.closest(point, eta_guess, window)`` of ONE point on scalars (the fallback
    of ``track`` in the compiled closed loop, ``uwb_ibe.fast_loop``): the nearest sample within
    ±half samples, one Newton step of the local model clipped to ±step; out (7,) = (η m,
    p − foot (3,) m, unit tangent (3,)). The same arithmetic as ``closest`` but for the distance
    sums (a loop here, a matrix product there: equal to rounding)."""
    n = table.shape[0]
    centre = int((eta_guess % length) / step) % n
    i = _nearest_sample(padded_points, padded_sq, n, pad, centre + pad - half, half, px, py, pz)
    gx, gy, gz = table[i, 0], table[i, 1], table[i, 2]
    tx, ty, tz = table[i, 3], table[i, 4], table[i, 5]
    kx, ky, kz = table[i, 6], table[i, 7], table[i, 8]
    rx, ry, rz = px - gx, py - gy, pz - gz
    delta = (rx * tx + ry * ty + rz * tz) / max(1.0 - (rx * kx + ry * ky + rz * kz), 0.1)
    delta = min(max(delta, -step), step)
    fx = gx + delta * (tx + 0.5 * delta * kx)
    fy = gy + delta * (ty + 0.5 * delta * ky)
    fz = gz + delta * (tz + 0.5 * delta * kz)
    ux, uy, uz = tx + delta * kx, ty + delta * ky, tz + delta * kz
    un = math.sqrt(ux * ux + uy * uy + uz * uz)
    out[0] = (table[i, 9] + delta) % length
    out[1], out[2], out[3] = px - fx, py - fy, pz - fz
    out[4], out[5], out[6] = ux / un, uy / un, uz / un


@njit(cache=True)
def track_one(table, padded_points, padded_sq, pad, half, step, length, px, py, pz, eta_guess, out):
    """``ReferencePath.track`` on scalars into out (7,): ``track_local``, and where it has not
    settled ``closest_local_one`` within ±half samples (the compiled closed loop calls it too)."""
    if not track_local(table, step, length, px, py, pz, eta_guess, out):
        closest_local_one(padded_points, padded_sq, table, pad, half, step, length, px, py, pz, eta_guess, out)
