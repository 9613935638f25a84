"""``uwb-ibe analyse observability``: how well a set-up lets a lap's MAP determine the trajectory
and the range biases (the analysis the thesis leaves to future work, appendix E).

For a scenario, one lap is flown in the simulator (``base``, lap ``lap`` of seed ``seed``) and the
framework's lap MAP is set up on it as the server would (``ibe``: all ranges, a bias trajectory
b_a(t) per anchor; ``ribe``/``ribe-thesis``: the line-of-sight ranges — the classifier's best
case — and one offset per anchor). At the truth (the true trajectory, the true barometer offset,
the best representable bias: each anchor's true range errors fitted by its bias model) the Fisher
information (``uwb_ibe.offboard.observability``) gives:

* the weakest directions: how little information they carry, what they move (common shift, yaw,
  the share in the position, attitude, bias and barometer parameters);
* the Cramér–Rao std of the common shift of the trajectory and of the barometer offset;
* per anchor, along the path: the predicted std of its range bias (b_a for IBE, o_a for RIBE) and
  of the range errors the RLS learns from (the trajectory's uncertainty alone, ``range_error_std``);
* what the model cannot represent: the rms of the true range errors about the best representable
  bias, per anchor, and where the MAP optimum lies (solved from the truth to convergence);
* with ``--candidates``: each extra or moved anchor ranked by the worst-determined shift it leaves.

``validate_theta_spread`` checks the prediction against the simulator: the std of θ after one lap
over seeds, against the std predicted by propagating the range errors' covariance (trajectory
uncertainty plus each range's own noise) through the first RLS update (5-15)/(5-16).
"""
from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uwb_ibe.offboard.lap_map import MAP_MAX_ITERATIONS, positions_at
from uwb_ibe.offboard.observability import (bias_width, covariance, fisher_information, map_spline, parameter_blocks,
                                    range_bias_std, range_error_gradient, range_error_std, truth_parameters,
                                    weakest_directions)
from uwb_ibe.offboard.rls import uniform_prior_weight
from uwb_ibe.offboard.bspline import UniformCubicBSpline, bias_trajectory_spline
from uwb_ibe.offboard.map_problem import MapProblem
from uwb_ibe.offboard.spline_map import average_imu, shift_rows, solve_map
from uwb_ibe.protocol.bias import make_parametrization
from uwb_ibe.protocol.frameworks import get_framework
from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.protocol.tuning import IbeTuning, parse_tuning

log = logging.getLogger(__name__)

__all__ = ["FRAMEWORKS", "LapModel", "lap_model", "analyse", "rank_candidates", "read_candidates",
           "validate_theta_spread", "write_report"]

#: the frameworks whose lap MAP can be analysed; an SBE's as the batch form of its augmented state
#: over the lap (the information its filter gathers in a lap: a Fourier profile of η per anchor)
FRAMEWORKS = ("ibe", "ribe", "ribe-thesis", "sbe", "sbe-3", "sbe-const")


@dataclass
class LapModel:
    """One lap's MAP at the truth: the problem, its spline, the true parameters x, the log, the
    framework's tuning, which ranges it uses (``selected`` (Nr,) bool) and the true range errors."""

    problem: MapProblem
    spline: UniformCubicBSpline
    x: np.ndarray
    log: dict
    tuning: object
    selected: np.ndarray
    true_error: np.ndarray
    path: ReferencePath
    regressors: np.ndarray | None = None     # (Nr, N_b) the SBE's profile rows at every range's true η


def _tuning(scenario, framework):
    """The framework's server tuning (an SBE: ribe's noise settings, its own σ_uwb of 4-1-1)."""
    from uwb_ibe.flight import hello_body

    if framework not in FRAMEWORKS:
        raise ValueError(f"observability is analysed for the lap MAP of {', '.join(FRAMEWORKS)}, not {framework!r}")
    if framework.startswith("sbe"):
        import inspect

        from uwb_ibe.onboard.sbe import SequentialBiasEstimator

        hello = hello_body(scenario, "ribe")
        tuning = parse_tuning(get_framework("ribe").tuning, hello["tuning"])
        uwb = inspect.signature(SequentialBiasEstimator).parameters["uwb_noise"].default
        return dataclasses.replace(tuning, uwb_std=float(uwb), attitude_prior_std=0.0)
    hello = hello_body(scenario, framework)
    return parse_tuning(get_framework(framework).tuning, hello["tuning"])


def lap_model(scenario, framework: str = "ibe", seed: int = 0, lap: int = 2, anchors=None, log=None) -> LapModel:
    """The framework's lap MAP at the truth of lap ``lap`` of a ``base`` flight (seed ``seed``).
    anchors (A, 3): other anchor positions for the same ranges' times (a candidate layout: their
    ranges taken as geometric, line of sight). log: a lap log to use instead of flying one.

    The MAP of a session's first lap: RIBE's prior on learned offsets and IBE's optional
    ``bias_prior_std`` (0 by default) are not in it, nor is the Huber loss (at the truth the
    line-of-sight ranges sit on its quadratic part). The attitude prior is, as the tuning has it."""
    from uwb_ibe.flight import fly

    tuning = _tuning(scenario, framework)
    if log is None:
        log = fly(scenario, "base", lap, seed, keep_logs=True).logs[lap - 1]
    anchor_positions = np.asarray(scenario.anchor_positions if anchors is None else anchors, dtype=np.float64)
    t_est = log["est_time"]
    p_range = positions_at(log["range_time"], t_est, log["true_position"])
    ranges, los = log["range"], log["range_los"].astype(bool)
    if anchors is not None:
        ranges = np.linalg.norm(anchor_positions[log["range_anchor"]] - p_range, axis=1)
        los = np.ones(ranges.size, bool)
    true_error = ranges - np.linalg.norm(anchor_positions[log["range_anchor"]] - p_range, axis=1)
    bias_points = int(tuning.bias_control_points) if isinstance(tuning, IbeTuning) else 0
    path = ReferencePath(scenario.waypoints)
    regressors = None
    if framework.startswith("sbe"):
        from uwb_ibe.onboard.sbe import SBE_FRAMEWORKS

        fourier = make_parametrization("fourier", SBE_FRAMEWORKS[framework]["n_basis"], path.length)
        regressors = fourier.regressors(path.closest(p_range).eta)
    selected = np.ones(ranges.size, bool) if bias_points or regressors is not None else los
    period = float(tuning.imu_period) or float(np.median(np.diff(t_est)))
    imu = average_imu(log["imu_time"], log["accel"], log["gyro"], period)
    problem = MapProblem(*imu, log["range_time"][selected], log["range_anchor"][selected], ranges[selected],
                         log["baro_time"], log["baro_altitude"], anchor_positions, accel_std=tuning.accel_std,
                         gyro_std=tuning.gyro_std, uwb_std=tuning.uwb_std, baro_std=tuning.baro_std,
                         attitude_prior_std=tuning.attitude_prior_std, bias_control_points=bias_points,
                         bias_regressors=regressors)
    spline = map_spline(problem, t_est, tuning.knot_spacing)
    A = anchor_positions.shape[0]
    t_sel, a_sel, e_sel = log["range_time"][selected], log["range_anchor"][selected], true_error[selected]
    if regressors is not None:
        bias = np.zeros((A, regressors.shape[1]))
        for a in range(A):
            m = a_sel == a
            if m.any():
                bias[a] = np.linalg.lstsq(regressors[m], e_sel[m], rcond=None)[0]
    elif bias_points:
        bias_spline = bias_trajectory_spline(spline, bias_points)
        bias = np.zeros((A, bias_points))
        for a in range(A):
            m = a_sel == a
            if m.any():
                bias[a] = bias_spline.fit(t_sel[m], e_sel[m][:, None])[:, 0]
    else:
        bias = np.array([e_sel[a_sel == a].mean() if np.any(a_sel == a) else 0.0 for a in range(A)])
    baro_offset = float(np.mean(log["baro_altitude"] - np.interp(log["baro_time"], t_est, log["true_position"][:, 2])))
    x = truth_parameters(problem, spline, t_est, log["true_position"], log["true_quaternion"], baro_offset, bias.ravel())
    return LapModel(problem, spline, x, log, tuning, selected, true_error, path, regressors)


def _shift_rows(model):
    return shift_rows(model.spline.n_control, model.x.size)


def _quadratic_std(rows, C) -> np.ndarray:
    """sqrt(rᵀCr) per row r of rows (R, n); inf where C is infinite on the parameters a row touches
    (an undetermined direction: 0·inf would give nan)."""
    out = np.empty(rows.shape[0])
    for k, r in enumerate(rows):
        used = r != 0
        block = C[np.ix_(used, used)]
        out[k] = np.inf if not np.all(np.isfinite(block)) else np.sqrt(max(float(r[used] @ block @ r[used]), 0.0))
    return out


def worst_shift_std(C, model) -> float:
    """The std (m) of the worst-determined common shift of the trajectory: the square root of the
    largest eigenvalue of its 3×3 covariance."""
    rows = _shift_rows(model)
    S = rows @ C @ rows.T
    if not np.all(np.isfinite(S)):
        return float("inf")
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (S + S.T)).max(), 0.0)))


def analyse(model: LapModel, n_directions: int = 5, solve: bool = True) -> dict:
    """The numbers of the report (see the module doc) for one ``LapModel``."""
    P, spline, x = model.problem, model.spline, model.x
    F = fisher_information(P, spline, x)
    C = covariance(F)
    rows = _shift_rows(model)
    blocks = parameter_blocks(P, spline)
    shift_std = _quadratic_std(rows, C)
    weak = weakest_directions(F, P, spline, x, count=n_directions)
    A = P.anchors.shape[0]
    t_all, a_all = model.log["range_time"], model.log["range_anchor"]
    t_sel, a_sel = t_all[model.selected], a_all[model.selected]
    p_true = positions_at(t_all, model.log["est_time"], model.log["true_position"])
    eta_all = model.path.closest(p_true).eta
    error_std = range_error_std(C, P, spline, x, t_all, a_all)
    bias_std = range_bias_std(C, P, spline, t_all, model.regressors)     # (A, Nr) at every range time
    L = bias_width(P)
    bias = x[blocks["range_bias"]].reshape(A, L)
    if model.regressors is not None:
        fitted = np.einsum("mj,mj->m", model.regressors[model.selected], bias[a_sel])
    elif L == 1:
        fitted = bias[a_sel, 0]
    else:
        bs = bias_trajectory_spline(spline, L)
        i, W = bs.basis(t_sel)
        fitted = np.einsum("mj,mj->m", W, bias[a_sel[:, None], i[:, None] + np.arange(4)])
    mismatch = model.true_error[model.selected] - fitted
    per_anchor = []
    for a in range(A):
        own = a_all == a
        sel = a_sel == a
        per_anchor.append({
            "anchor": a, "ranges_used": int(sel.sum()),
            "bias_std_median": float(np.median(bias_std[a, own])) if own.any() else float("nan"),
            "bias_std_max": float(np.max(bias_std[a, own])) if own.any() else float("nan"),
            "range_error_std_median": float(np.median(error_std[own])) if own.any() else float("nan"),
            "mismatch_rms": float(np.sqrt(np.mean(mismatch[sel] ** 2))) if sel.any() else float("nan")})
    kind = ("a Fourier profile of η" if model.regressors is not None else
            "bias trajectories" if L > 1 else "offsets")
    out = {"framework_model": kind, "n_parameters": int(x.size),
           "shift_std": shift_std.tolist(), "baro_offset_std": float(np.sqrt(C[-1, -1])),
           "worst_shift_std": worst_shift_std(C, model),
           "weakest": [{"information": d.information, "translation": d.translation.tolist(), "yaw": d.yaw,
                        "share": d.share} for d in weak],
           "anchors": per_anchor,
           "along_path": {"eta": eta_all, "anchor": a_all, "bias_std": bias_std[a_all, np.arange(a_all.size)],
                          "range_error_std": error_std}}
    if solve:
        # where the MAP's optimum lies: solved from the truth to convergence
        t = model.log["est_time"]
        res = solve_map(P, model.log["true_position"], model.log["true_quaternion"], t,
                        baro_offset=float(x[-1]), initial_bias=x[blocks["range_bias"]],
                        knot_spacing=model.tuning.knot_spacing, max_iterations=10 * MAP_MAX_ITERATIONS,
                        tolerance=1e-10)
        d = res.position(t) - model.log["true_position"]
        out["optimum"] = {"converged": bool(res.converged), "iterations": int(res.iterations),
                          "shift": d.mean(axis=0).tolist(),
                          "position_error_median": float(np.median(np.linalg.norm(d, axis=1)))}
        out["onboard_position_error_median"] = float(np.median(np.linalg.norm(
            model.log["est_position"] - model.log["true_position"], axis=1)))
    return out


def read_candidates(path) -> list:
    """Candidate layouts from a text file, one per line: ``add X Y Z`` (an extra anchor) or
    ``move K X Y Z`` (anchor K to a new place); ``#`` starts a comment. ValueError naming the
    line for anything else."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        try:
            if words[0] == "add" and len(words) == 4:
                out.append(("add", None, np.array([float(w) for w in words[1:]])))
                continue
            if words[0] == "move" and len(words) == 5:
                out.append(("move", int(words[1]), np.array([float(w) for w in words[2:]])))
                continue
        except ValueError:
            pass
        raise ValueError(f"{path}:{n}: expected 'add X Y Z' or 'move K X Y Z', got {line.strip()!r}")
    if not out:
        raise ValueError(f"{path}: no candidate (lines 'add X Y Z' or 'move K X Y Z')")
    return out


def rank_candidates(scenario, framework, candidates, seed=0, lap=2, log=None) -> list:
    """Each candidate's worst-determined shift std (m) on the same lap, best first, with the
    layout as it is ("as is"). An added anchor ranges at anchor 0's times, besides every range of
    the lap (so an added anchor can only lower the std); a moved anchor keeps its times. Candidate
    ranges are taken as geometric and line of sight (the simulator's obstacles are not consulted)."""
    from uwb_ibe.flight import fly

    if log is None:
        log = fly(scenario, "base", lap, seed, keep_logs=True).logs[lap - 1]
    base = np.asarray(scenario.anchor_positions, dtype=np.float64)
    rows = []

    def score(anchors, lap_log):
        m = lap_model(scenario, framework, anchors=anchors, log=lap_log)
        return worst_shift_std(covariance(fisher_information(m.problem, m.spline, m.x)), m)

    rows.append({"candidate": "as is", "worst_shift_std": score(base, log)})
    for kind, k, position in candidates:
        lap_log = dict(log)
        if kind == "add":
            anchors = np.vstack([base, position])
            # the new anchor's ranges at anchor 0's times, added to the lap's (its information only adds)
            new = np.flatnonzero(log["range_anchor"] == 0)
            for key in ("range_time", "range", "range_los"):
                lap_log[key] = np.concatenate([log[key], log[key][new]])
            lap_log["range_anchor"] = np.concatenate([log["range_anchor"], np.full(new.size, base.shape[0])])
            label = f"add ({position[0]:g}, {position[1]:g}, {position[2]:g})"
        else:
            if not 0 <= k < base.shape[0]:
                raise ValueError(f"candidate 'move {k} ...': the set-up has anchors 0..{base.shape[0] - 1}")
            anchors = base.copy()
            anchors[k] = position
            label = f"move {k} to ({position[0]:g}, {position[1]:g}, {position[2]:g})"
        rows.append({"candidate": label, "worst_shift_std": score(anchors, lap_log)})
    return sorted(rows, key=lambda r: r["worst_shift_std"])


def validate_theta_spread(scenario, framework="ibe", seeds=8, lap=2) -> dict:
    """Predicted against empirical std of θ after one lap, per anchor (median over the knots).

    For each seed: a ``base`` flight, its lap ``lap`` processed by a fresh server session of the
    framework (θ(1)); its predicted covariance from that lap's truth: the range errors e the RLS is
    fed (2-2) err by u_kᵀ δp(t_k) (the MAP's Cramér–Rao covariance) plus their own noise (the
    spread of the true errors about the anchor's true profile, estimated by a running mean along
    η), propagated through the first RLS update. Returns per anchor the median predicted std over
    seeds and the empirical std over seeds (medians over the profile's knots), and their ratio."""
    from uwb_ibe.offboard.session import Session
    from uwb_ibe.flight import fly, hello_body

    if not get_framework(framework).needs_server or framework not in FRAMEWORKS:
        raise ValueError(f"the θ spread check runs the server's lap update (ibe, ribe, ribe-thesis), not {framework}")
    hello = hello_body(scenario, framework)
    path = ReferencePath(scenario.waypoints)
    par = make_parametrization(hello["parametrization"], hello["n_basis"], path.length)
    thetas, predicted = [], []
    for seed in range(seeds):
        lap_log = fly(scenario, "base", lap, seed, keep_logs=True).logs[lap - 1]
        session = Session("v", hello)
        body = {"iteration": 1, "baro_offset": 0.0, **lap_log}
        update = session.process(body)
        if update["status"] != "updated":
            log.warning("seed %d: the lap was kept (%s)", seed, update.get("reason"))
            continue
        thetas.append(np.asarray(update["theta_mean"]))
        model = lap_model(scenario, framework, log=lap_log)
        C = covariance(fisher_information(model.problem, model.spline, model.x))
        t, a = lap_log["range_time"], lap_log["range_anchor"]
        p_true = positions_at(t, lap_log["est_time"], lap_log["true_position"])
        eta = path.closest(p_true).eta
        H = par.regressors(eta)
        counted = max(1, int(np.median(np.bincount(a, minlength=scenario.anchor_positions.shape[0]))))
        W = uniform_prior_weight(par, session.tuning.n_prior_samples or counted)
        # the trajectory part: δe_k = g_kᵀ δc_p, g_k (3K,) sparse
        K = model.spline.n_control
        g, cols = range_error_gradient(model.problem, model.spline, model.x, t, a)
        G = np.zeros((t.size, 3 * K))
        np.put_along_axis(G, cols, g, axis=1)
        Cpp = C[: 3 * K, : 3 * K]
        noise = _local_variance(eta, a, model.true_error, path.length)
        per_anchor = []
        for k in range(scenario.anchor_positions.shape[0]):
            m = a == k
            Hk, Gk = H[m], G[m]
            Phi = session.tuning.forgetting * W + Hk.T @ Hk                 # Φ(1) = λ̄ Φ(0) + HᵀH (5-15)
            B = np.linalg.solve(Phi, Hk.T)                                   # (N_b, M)
            cov = B @ (Gk @ Cpp @ Gk.T + np.diag(noise[m])) @ B.T
            per_anchor.append(np.sqrt(np.maximum(np.diag(cov), 0.0)))
        predicted.append(per_anchor)
    if len(thetas) < 3:
        raise ValueError(f"only {len(thetas)} of {seeds} seeds gave an update: too few for a spread")
    thetas = np.array(thetas)                                                # (S, A, N_b)
    empirical = np.median(thetas.std(axis=0, ddof=1), axis=1)                # (A,)
    pred = np.median(np.median(np.array(predicted), axis=0), axis=1)         # (A,)
    return {"framework": framework, "seeds": int(len(thetas)), "predicted": pred.tolist(),
            "empirical": empirical.tolist(), "ratio": (empirical / pred).tolist()}


def _local_variance(eta, anchor, error, length, window: float = 0.25):
    """(M,) each range's own noise variance: the mean squared deviation of the anchor's true errors
    from their running mean over ±``window`` m of path (wrapping at the lap)."""
    out = np.empty(eta.size)
    for a in np.unique(anchor):
        idx = np.flatnonzero(anchor == a)
        order = idx[np.argsort(eta[idx])]
        e, s = error[order], eta[order]
        s2 = np.concatenate([s - length, s, s + length])
        e2 = np.tile(e, 3)
        c1 = np.concatenate([[0.0], np.cumsum(e2)])
        c2 = np.concatenate([[0.0], np.cumsum(e2 * e2)])
        lo = np.searchsorted(s2, s - window)
        hi = np.searchsorted(s2, s + window, side="right")
        n = hi - lo
        mean = (c1[hi] - c1[lo]) / n
        out[order] = np.maximum((c2[hi] - c2[lo]) / n - mean * mean, 0.0) * n / np.maximum(n - 1, 1)
    return out


def write_report(results: dict, out: Path, candidates=None, validation=None,
                 command: str = "uwb-ibe analyse observability") -> list:
    """OUT/observability.md (tables), OUT/observability.json (every number) and one plot per
    framework, OUT/bias_std_<framework>.png: the predicted std of each anchor's range bias and of
    its range errors along the path. Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    lines = []
    for (setup, framework), r in results.items():
        lines += [f"## {setup}, {framework} ({r['framework_model']}, {r['n_parameters']} parameters)", "",
                  f"Cramér–Rao std of the common shift of the trajectory: x {r['shift_std'][0]:.3f} m, "
                  f"y {r['shift_std'][1]:.3f} m, z {r['shift_std'][2]:.3f} m (worst direction "
                  f"{r['worst_shift_std']:.3f} m); barometer offset {r['baro_offset_std']:.3f} m.", ""]
        if "optimum" in r:
            o = r["optimum"]
            lines += [f"The MAP's optimum, solved from the truth ({o['iterations']} iterations"
                      f"{'' if o['converged'] else ', not converged'}): shift ({o['shift'][0]:+.3f}, "
                      f"{o['shift'][1]:+.3f}, {o['shift'][2]:+.3f}) m, median position error "
                      f"{o['position_error_median']:.3f} m (the onboard estimate's: "
                      f"{r['onboard_position_error_median']:.3f} m).", ""]
        lines += ["Weakest directions (information relative to the best-determined direction, unit-scaled "
                  "parameters):", "",
                  "| information | shift per unit step (m) | yaw (rad) | position | attitude | bias | barometer |",
                  "|---|---|---|---|---|---|---|"]
        for d in r["weakest"]:
            s = d["share"]
            tr = ", ".join(f"{v:+.3f}" for v in d["translation"])
            lines.append(f"| {d['information']:.2e} | ({tr}) | {d['yaw']:+.4f} | {s['position']:.2f} | "
                         f"{s['quaternion']:.2f} | {s['range_bias']:.2f} | {s['baro_offset']:.2f} |")
        lines += ["", "| anchor | ranges used | bias std median (m) | bias std max (m) | range-error std median (m) "
                  "| not representable, rms (m) |", "|---|---|---|---|---|---|"]
        for a in r["anchors"]:
            lines.append(f"| {a['anchor']} | {a['ranges_used']} | {a['bias_std_median']:.3f} | {a['bias_std_max']:.3f} | "
                         f"{a['range_error_std_median']:.3f} | {a['mismatch_rms']:.3f} |")
        lines.append("")
        # the plot
        ap = r["along_path"]
        anchors = sorted(set(int(k) for k in ap["anchor"]))
        fig, axes = plt.subplots(len(anchors), 1, figsize=(7, 1.5 * len(anchors) + 1), sharex=True, squeeze=False)
        for ax, a in zip(axes[:, 0], anchors):
            m = ap["anchor"] == a
            order = np.argsort(ap["eta"][m])
            ax.plot(ap["eta"][m][order], ap["bias_std"][m][order], label="range bias")
            ax.plot(ap["eta"][m][order], ap["range_error_std"][m][order], label="range error (trajectory)")
            ax.set_ylabel(f"anchor {a}\nstd (m)")
        axes[0, 0].legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("path variable η (m)")
        fig.suptitle(f"{setup}, {framework}: predicted std along the path")
        fig.tight_layout()
        png = out / f"bias_std_{setup}_{framework}.png"
        fig.savefig(png, dpi=90)
        plt.close(fig)
        files.append(png)
        lines += [f"![{setup} {framework}]({png.name})", ""]
    if candidates:
        lines += ["## Candidate layouts", "", "Ranked by the std of the worst-determined common shift (lower is "
                  "better); candidate ranges are taken as geometric and line of sight.", "",
                  "| rank | candidate | worst shift std (m) |", "|---|---|---|"]
        for n, c in enumerate(candidates, 1):
            lines.append(f"| {n} | {c['candidate']} | {c['worst_shift_std']:.4f} |")
        lines.append("")
    if validation:
        lines += ["## Predicted against empirical θ spread", "",
                  "θ after one lap over seeds; per anchor, medians over the profile's knots.", "",
                  "| set-up | framework | anchor | predicted std (m) | empirical std (m) | ratio |", "|---|---|---|---|---|---|"]
        for (setup, framework), v in validation.items():
            for a, (p, e, q) in enumerate(zip(v["predicted"], v["empirical"], v["ratio"])):
                lines.append(f"| {setup} | {framework} | {a} | {p:.4f} | {e:.4f} | {q:.2f} |")
        lines.append("")
    md = out / "observability.md"
    md.write_text(f"# Observability of the lap MAP\n\nGenerated by `{command}`.\n\n" + "\n".join(lines))
    files.append(md)

    def plain(v):
        if isinstance(v, np.ndarray):
            return v.tolist()
        raise TypeError(type(v))

    doc = {f"{s}/{f}": {k: v for k, v in r.items() if k != "along_path"} for (s, f), r in results.items()}
    if candidates:
        doc["candidates"] = candidates
    if validation:
        doc["validation"] = {f"{s}/{f}": v for (s, f), v in validation.items()}
    js = out / "observability.json"
    js.write_text(json.dumps(doc, indent=1, default=plain))
    files.append(js)
    return files
