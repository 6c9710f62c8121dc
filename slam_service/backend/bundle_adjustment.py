"""Global bundle adjustment over all keyframes and landmarks at the end of a run (DESIGN.md, "Layers";
notes 6.1 Gauss-Newton, 6.2 Levenberg-Marquardt, errata 9 and 10).

The graph is the online backend's, rebuilt in one piece: the same observation factors (``factors/``),
the same gauge prior on the first keyframe (and, mono, the same prior on the first baseline's length),
the same weak priors. ``MapProblem`` is that graph as plain arrays; ``VisualBackend.map_problem()``
produces it and ``bundle_adjust`` solves it with gtsam's LM, GN or Dogleg.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import NDArray

from slam_service.backend.factors import MAX_ID, FactorBuilder
from slam_service.config import BackendConfig
from slam_service.geometry.gtsam_interop import pose_from_gtsam, pose_to_gtsam
from slam_service.messages import Rig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class BundleAdjustmentError(ValueError):
    """A malformed MapProblem (the message names the field and the limit)."""


@dataclass(frozen=True)
class MapProblem:
    """A bundle-adjustment problem: initial values, observations and priors, as arrays."""

    kf_ids: IntArray  # (K,)
    T_w_c: FloatArray  # (K, 4, 4) initial poses
    landmark_ids: IntArray  # (P,)
    landmark_p_w: FloatArray  # (P, 3) initial points
    obs_kf_ids: IntArray  # (M,)
    obs_landmark_ids: IntArray  # (M,)
    obs_uv: FloatArray  # (M, 2)
    obs_u_right: FloatArray  # (M,) NaN for a mono observation
    prior_kf_ids: IntArray  # (Q,) pose priors: the gauge prior first, then the weak keyframe priors
    prior_T_w_c: FloatArray  # (Q, 4, 4)
    prior_sigmas: FloatArray  # (Q, 6) rotation [rad] then translation [m]
    range_kf_ids: IntArray  # (R, 2) mono scale: distance between two keyframe centres
    range_m: FloatArray  # (R,)
    range_sigma: FloatArray  # (R,)
    landmark_prior_ids: IntArray  # (S,) weak priors on landmarks
    landmark_prior_p_w: FloatArray  # (S, 3)
    landmark_prior_sigma: FloatArray  # (S,)


@dataclass(frozen=True)
class BundleAdjustmentResult:
    """The optimised map and how the optimizer got there (cost = gtsam's 0.5 sum of robust whitened
    squares; rms_px = RMS of the un-robustified residual per observation axis, in pixels)."""

    kf_ids: IntArray
    T_w_c: FloatArray
    landmark_ids: IntArray
    landmark_p_w: FloatArray
    method: str
    cost_before: float
    cost_after: float
    rms_px_before: float
    rms_px_after: float
    iterations: int
    time_s: float
    status: str = "ok"  # or the reason a RuntimeError from gtsam was recovered from

    def report(self) -> dict[str, float | int | str]:
        """How the adjustment went, as ``report.json``'s ``final_ba`` gives it (and a finish operation)."""
        return {
            "method": self.method,
            "cost_before": self.cost_before,
            "cost_after": self.cost_after,
            "rms_px_before": self.rms_px_before,
            "rms_px_after": self.rms_px_after,
            "iterations": self.iterations,
            "time_s": self.time_s,
            "status": self.status,
        }


def _check_problem(p: MapProblem) -> None:
    def shape(name: str, arr: np.ndarray, tail: tuple[int, ...], n: int | None = None) -> int:
        if arr.ndim != 1 + len(tail) or arr.shape[1:] != tail or (n is not None and arr.shape[0] != n):
            want = ("N" if n is None else str(n), *map(str, tail))
            raise BundleAdjustmentError(
                f"MapProblem.{name} must have shape ({', '.join(want)}), got {arr.shape}"
            )
        return int(arr.shape[0])

    k = shape("kf_ids", p.kf_ids, ())
    shape("T_w_c", p.T_w_c, (4, 4), k)
    n = shape("landmark_ids", p.landmark_ids, ())
    shape("landmark_p_w", p.landmark_p_w, (3,), n)
    m = shape("obs_kf_ids", p.obs_kf_ids, ())
    shape("obs_landmark_ids", p.obs_landmark_ids, (), m)
    shape("obs_uv", p.obs_uv, (2,), m)
    shape("obs_u_right", p.obs_u_right, (), m)
    q = shape("prior_kf_ids", p.prior_kf_ids, ())
    shape("prior_T_w_c", p.prior_T_w_c, (4, 4), q)
    shape("prior_sigmas", p.prior_sigmas, (6,), q)
    r = shape("range_kf_ids", p.range_kf_ids, (2,))
    shape("range_m", p.range_m, (), r)
    shape("range_sigma", p.range_sigma, (), r)
    s = shape("landmark_prior_ids", p.landmark_prior_ids, ())
    shape("landmark_prior_p_w", p.landmark_prior_p_w, (3,), s)
    shape("landmark_prior_sigma", p.landmark_prior_sigma, (), s)
    for name, ids in (("kf_ids", p.kf_ids), ("landmark_ids", p.landmark_ids)):
        if np.unique(ids).size != ids.size:
            raise BundleAdjustmentError(f"MapProblem.{name} has duplicates")
        if ids.size and (ids.min() < 0 or ids.max() > MAX_ID):
            raise BundleAdjustmentError(f"MapProblem.{name} must lie in [0, {MAX_ID}]")
    for name, ids, known in (
        ("obs_kf_ids", p.obs_kf_ids, p.kf_ids),
        ("obs_landmark_ids", p.obs_landmark_ids, p.landmark_ids),
        ("prior_kf_ids", p.prior_kf_ids, p.kf_ids),
        ("range_kf_ids", p.range_kf_ids.reshape(-1), p.kf_ids),
        ("landmark_prior_ids", p.landmark_prior_ids, p.landmark_ids),
    ):
        missing = np.setdiff1d(ids, known)
        if missing.size:
            raise BundleAdjustmentError(f"MapProblem.{name} refers to unknown ids, e.g. {int(missing[0])}")
    for name, arr in (
        ("T_w_c", p.T_w_c),
        ("landmark_p_w", p.landmark_p_w),
        ("obs_uv", p.obs_uv),
        ("prior_T_w_c", p.prior_T_w_c),
        ("prior_sigmas", p.prior_sigmas),
        ("range_m", p.range_m),
        ("range_sigma", p.range_sigma),
        ("landmark_prior_p_w", p.landmark_prior_p_w),
        ("landmark_prior_sigma", p.landmark_prior_sigma),
    ):
        if not np.all(np.isfinite(arr)):
            raise BundleAdjustmentError(f"MapProblem.{name} has non-finite entries")
    for name, arr in (("prior_sigmas", p.prior_sigmas), ("range_sigma", p.range_sigma)):
        if np.any(arr <= 0.0):
            raise BundleAdjustmentError(f"MapProblem.{name} must be > 0")
    if np.any(p.landmark_prior_sigma <= 0.0):
        raise BundleAdjustmentError("MapProblem.landmark_prior_sigma must be > 0")
    if np.any(np.isinf(p.obs_u_right)):
        raise BundleAdjustmentError("MapProblem.obs_u_right must be finite or NaN")


def build_graph(
    problem: MapProblem, builder: FactorBuilder
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The factor graph and initial values of a MapProblem, with the builder's factors."""
    _check_problem(problem)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for kf, T in zip(problem.kf_ids.tolist(), problem.T_w_c, strict=True):
        values.insert(X(kf), pose_to_gtsam(T))
    for j, p in zip(problem.landmark_ids.tolist(), problem.landmark_p_w, strict=True):
        values.insert(L(j), p.copy())
    for kf, T, sig in zip(
        problem.prior_kf_ids.tolist(), problem.prior_T_w_c, problem.prior_sigmas, strict=True
    ):
        graph.add(builder.pose_prior(kf, T, sig))
    for (a, b), d, sig in zip(
        problem.range_kf_ids.tolist(), problem.range_m.tolist(), problem.range_sigma.tolist(), strict=True
    ):
        graph.add(builder.scale_prior(a, b, d, sig))
    for j, p, sig in zip(
        problem.landmark_prior_ids.tolist(),
        problem.landmark_prior_p_w,
        problem.landmark_prior_sigma.tolist(),
        strict=True,
    ):
        graph.add(builder.landmark_prior(j, p, sig))
    for kf, j, (u, v), ur in zip(
        problem.obs_kf_ids.tolist(),
        problem.obs_landmark_ids.tolist(),
        problem.obs_uv.tolist(),
        problem.obs_u_right.tolist(),
        strict=True,
    ):
        graph.add(builder.observation(kf, j, u, v, ur))
    return graph, values


def _rms_px(problem: MapProblem, builder: FactorBuilder, values: gtsam.Values) -> float:
    """RMS pixel residual per axis of all observations at ``values`` (behind-camera points excluded)."""
    if problem.obs_kf_ids.size == 0:
        return 0.0
    kf_index = {kf: i for i, kf in enumerate(problem.kf_ids.tolist())}
    lm_index = {j: i for i, j in enumerate(problem.landmark_ids.tolist())}
    T = np.stack([pose_from_gtsam(values.atPose3(X(kf))) for kf in problem.kf_ids.tolist()])
    P = np.stack([np.asarray(values.atPoint3(L(j))) for j in problem.landmark_ids.tolist()])
    ki = np.array([kf_index[k] for k in problem.obs_kf_ids.tolist()], dtype=np.int64)
    li = np.array([lm_index[j] for j in problem.obs_landmark_ids.tolist()], dtype=np.int64)
    chi2, _bound, _depth = builder.chi2(T[ki], P[li], problem.obs_uv, problem.obs_u_right)
    dof = np.where(builder.is_stereo(problem.obs_uv, problem.obs_u_right), 3.0, 2.0)
    ok = np.isfinite(chi2)
    if not ok.any():
        return float("inf")
    return float(np.sqrt(np.sum(chi2[ok]) / np.sum(dof[ok])) * builder.config.pixel_sigma)


def _optimizer(
    method: str, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, config: BackendConfig
) -> gtsam.NonlinearOptimizer:
    c = config.bundle_adjustment
    if method == "lm":
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(c.max_iterations)
        lm.setRelativeErrorTol(c.relative_error_tol)
        lm.setAbsoluteErrorTol(c.absolute_error_tol)
        return gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
    if method == "gn":
        gn = gtsam.GaussNewtonParams()
        gn.setMaxIterations(c.max_iterations)
        gn.setRelativeErrorTol(c.relative_error_tol)
        gn.setAbsoluteErrorTol(c.absolute_error_tol)
        return gtsam.GaussNewtonOptimizer(graph, values, gn)
    dl = gtsam.DoglegParams()
    dl.setMaxIterations(c.max_iterations)
    dl.setRelativeErrorTol(c.relative_error_tol)
    dl.setAbsoluteErrorTol(c.absolute_error_tol)
    return gtsam.DoglegOptimizer(graph, values, dl)


def bundle_adjust(problem: MapProblem, rig: Rig, config: BackendConfig) -> BundleAdjustmentResult:
    """Optimise all keyframes and landmarks of ``problem`` with config.bundle_adjustment.method.

    A RuntimeError from gtsam (an indeterminate system in GN, say) is recovered from: GN and Dogleg fall
    back to LM; if LM raises too, the initial values are returned with the reason in ``status``.
    """
    builder = FactorBuilder(rig, config)
    graph, initial = build_graph(problem, builder)
    cost_before = float(graph.error(initial))
    method: str = config.bundle_adjustment.method
    failures: list[str] = []
    result, iterations = initial, 0
    t0 = time.perf_counter()
    for attempt in [method] if method == "lm" else [method, "lm"]:
        try:
            optimizer = _optimizer(attempt, graph, initial, config)
            result = optimizer.optimize()
            iterations = int(optimizer.iterations())
            method = attempt
            break
        except RuntimeError as e:
            lines = str(e).strip().splitlines()
            failures.append(f"{attempt} raised: {lines[0] if lines else type(e).__name__}")
            result, iterations = initial, 0
    elapsed = time.perf_counter() - t0
    if not failures:
        status = "ok"
    elif iterations or method != config.bundle_adjustment.method:
        status = "; ".join(failures) + "; fell back to lm"
    else:
        status = "; ".join(failures) + "; not optimised"
    T_out = np.stack([pose_from_gtsam(result.atPose3(X(kf))) for kf in problem.kf_ids.tolist()]).reshape(
        -1, 4, 4
    )
    P_out = np.array([np.asarray(result.atPoint3(L(j))) for j in problem.landmark_ids.tolist()]).reshape(
        -1, 3
    )
    return BundleAdjustmentResult(
        kf_ids=problem.kf_ids.copy(),
        T_w_c=T_out,
        landmark_ids=problem.landmark_ids.copy(),
        landmark_p_w=P_out,
        method=method,
        cost_before=cost_before,
        cost_after=float(graph.error(result)),
        rms_px_before=_rms_px(problem, builder, initial),
        rms_px_after=_rms_px(problem, builder, result),
        iterations=iterations,
        time_s=elapsed,
        status=status,
    )
