"""Pose-graph optimisation (DESIGN.md, "Layers"; notes 6.1 Gauss-Newton and 6.2 Levenberg-Marquardt,
DESIGN errata 9-10): batch LM, Gauss-Newton or Dogleg, or incremental iSAM2, over a ``PoseGraph`` from
odometry, chordal (3D, ``gtsam.InitializePose3``) or LAGO (2D, ``gtsam.lago``) initial values.

The problem is the one of gtsam's ``Pose2SLAMExample_g2o.py`` / ``Pose3SLAMExample_g2o.py``, so errors
compare with ``../shared/data/pose_graphs/EXPECTED.md``: the file's between factors plus one prior on
the lowest key, at its initial value, that fixes the gauge (a pose graph only constrains relative poses);
error = ``graph.error`` = 0.5 * sum of squared whitened residuals, prior included.

A failure inside GTSAM (``RuntimeError`` for an indeterminant system, ``ValueError`` / ``IndexError``
from LAGO on non-diagonal noise) is caught where it happens and returned as a ``Status``; it never
escapes ``optimize_pose_graph``.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass
from enum import StrEnum

import gtsam
import numpy as np

from slam_service.backend.g2o import Pose, PoseGraph, PoseGraphError


class PoseGraphOptionsError(PoseGraphError):
    """Options that do not apply (unknown method, an initialisation for the other dimension, ...)."""


class Method(StrEnum):
    """Optimiser: batch Levenberg-Marquardt, Gauss-Newton, Dogleg, or incremental iSAM2."""

    LM = "lm"
    GN = "gn"
    DOGLEG = "dogleg"
    ISAM2 = "isam2"


class Init(StrEnum):
    """Initial values: the file's (odometry), chordal relaxation (3D) or LAGO (2D)."""

    ODOMETRY = "odometry"
    CHORDAL = "chordal"
    LAGO = "lago"


class Status(StrEnum):
    """How an optimisation ended."""

    OK = "ok"  # the optimiser's convergence test passed
    MAX_ITERATIONS = "max_iterations"  # stopped by the iteration limit
    TIME_LIMIT = "time_limit"  # iSAM2 stopped adding poses at time_limit_s; final error not computed
    DIVERGED = "diverged"  # the final error is above the initial one (Gauss-Newton can)
    INIT_FAILED = "init_failed"  # chordal / LAGO raised inside GTSAM; see message
    OPTIMIZER_FAILED = "optimizer_failed"  # the optimiser raised inside GTSAM; see message


# The gauge prior of gtsam's g2o examples: variances in gtsam's tangent order.
PRIOR_VARIANCES_2D = (1e-6, 1e-6, 1e-8)  # x, y, theta
PRIOR_VARIANCES_3D = (1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4)  # rotation, translation

# gtsam reports failures as these (C++ runtime_error, invalid_argument, out_of_range).
_GTSAM_ERRORS = (RuntimeError, ValueError, IndexError)


@dataclass(frozen=True, eq=False)
class PoseGraphResult:
    """What an optimisation gives: values, errors before and after (prior included), iterations
    (iSAM2: ``update`` calls), optimiser wall time (``optimize()`` only, as EXPECTED.md times it; iSAM2:
    all updates), status. Errors are NaN where they could not be computed (see ``status``)."""

    values: gtsam.Values
    initial_error: float
    final_error: float
    iterations: int
    time_s: float
    status: Status
    method: Method
    init: Init
    init_time_s: float = 0.0
    message: str = ""


def applicable_inits(is3d: bool) -> tuple[Init, ...]:
    """The initialisations that apply to a 2D or a 3D graph."""
    return (Init.ODOMETRY, Init.CHORDAL) if is3d else (Init.ODOMETRY, Init.LAGO)


def lowest_key(pg: PoseGraph) -> int:
    """The key the gauge prior holds."""
    return min(pg.initial.keys())


def gauge_prior(pg: PoseGraph) -> gtsam.NonlinearFactor:
    """Prior on the lowest pose at its initial value: a pose graph fixes only relative poses, so one
    pose must be held or the normal equations are singular."""
    key = lowest_key(pg)
    if pg.is3d:
        model = gtsam.noiseModel.Diagonal.Variances(np.array(PRIOR_VARIANCES_3D))
        return gtsam.PriorFactorPose3(key, pg.initial.atPose3(key), model)
    model = gtsam.noiseModel.Diagonal.Variances(np.array(PRIOR_VARIANCES_2D))
    return gtsam.PriorFactorPose2(key, pg.initial.atPose2(key), model)


def graph_with_prior(pg: PoseGraph) -> gtsam.NonlinearFactorGraph:
    """The file's factors plus the gauge prior: the graph whose error we minimise and report."""
    graph = gtsam.NonlinearFactorGraph(pg.graph)
    graph.add(gauge_prior(pg))
    return graph


def initial_estimate(pg: PoseGraph, init: Init | str, graph: gtsam.NonlinearFactorGraph) -> gtsam.Values:
    """Initial values; ``graph`` is ``graph_with_prior(pg)``. Chordal and LAGO may raise gtsam's errors."""
    init = _init(pg, init)
    if init is Init.ODOMETRY:
        return gtsam.Values(pg.initial)
    if init is Init.CHORDAL:
        values = gtsam.InitializePose3.initialize(graph)
    else:
        values = gtsam.lago.initialize(graph)
    if sorted(values.keys()) != sorted(pg.initial.keys()):
        raise RuntimeError(f"{init} initialisation returned {values.size()} values for {pg.num_poses} poses")
    return values


def _init(pg: PoseGraph, init: Init | str) -> Init:
    try:
        parsed = Init(init)
    except ValueError:
        raise PoseGraphOptionsError(
            pg.path, f"unknown initialisation {init!r} (choose from {', '.join(Init)})"
        ) from None
    if parsed not in applicable_inits(pg.is3d):
        choices = ", ".join(applicable_inits(pg.is3d))
        raise PoseGraphOptionsError(
            pg.path,
            f"initialisation {parsed} does not apply to a {'3D' if pg.is3d else '2D'} graph ({choices})",
        )
    return parsed


def _method(pg: PoseGraph, method: Method | str) -> Method:
    try:
        return Method(method)
    except ValueError:
        raise PoseGraphOptionsError(
            pg.path, f"unknown method {method!r} (choose from {', '.join(Method)})"
        ) from None


def _error(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    return float(graph.error(values))


def _message(e: BaseException) -> str:
    """gtsam's messages span many lines; the first non-empty ones say what happened."""
    text = " ".join(line.strip() for line in str(e).splitlines() if line.strip())
    return f"{type(e).__name__}: {text[:300]}"


def optimize_pose_graph(
    pg: PoseGraph,
    method: Method | str = Method.LM,
    init: Init | str = Init.ODOMETRY,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-5,
    absolute_error_tol: float = 1e-5,
    relinearize_threshold: float = 0.1,
    relinearize_skip: int = 1,
    isam2_extra_updates: int = 5,
    time_limit_s: float | None = None,
) -> PoseGraphResult:
    """Optimise ``pg`` with ``method`` from ``init`` values (gtsam's default parameters otherwise).

    Batch methods stop at ``max_iterations`` or when the error decreases by less than the relative or
    absolute tolerance. iSAM2 adds the poses one by one in key order, each with the edges whose larger
    key it is (the gauge prior with the lowest); a new pose starts from the current estimate of its
    earlier neighbour composed with the first such edge (``init='odometry'``) or from the chordal /
    LAGO values; then ``isam2_extra_updates`` more ``update()`` calls. ``relinearize_threshold`` and
    ``relinearize_skip`` are iSAM2's (the defaults are EXPECTED.md's reference run; gtsam's own skip is
    10, faster). ``time_limit_s`` (iSAM2 only) stops adding poses once exceeded (``Status.TIME_LIMIT``).
    Never raises a gtsam error.
    """
    method = _method(pg, method)
    init = _init(pg, init)
    if max_iterations < 1:
        raise PoseGraphOptionsError(pg.path, f"max_iterations must be >= 1, not {max_iterations}")
    if isam2_extra_updates < 0:
        raise PoseGraphOptionsError(pg.path, f"isam2_extra_updates must be >= 0, not {isam2_extra_updates}")
    if relinearize_skip < 1:
        raise PoseGraphOptionsError(pg.path, f"relinearize_skip must be >= 1, not {relinearize_skip}")
    if time_limit_s is not None and not time_limit_s > 0.0:
        raise PoseGraphOptionsError(pg.path, f"time_limit_s must be > 0, not {time_limit_s}")
    for name, tol in (
        ("relative_error_tol", relative_error_tol),
        ("absolute_error_tol", absolute_error_tol),
        ("relinearize_threshold", relinearize_threshold),
    ):
        if not (math.isfinite(tol) and tol >= 0.0):
            raise PoseGraphOptionsError(pg.path, f"{name} must be a finite number >= 0, not {tol}")

    graph = graph_with_prior(pg)
    t0 = time.perf_counter()
    try:
        start = initial_estimate(pg, init, graph)
    except _GTSAM_ERRORS as e:
        return PoseGraphResult(
            values=gtsam.Values(pg.initial),
            initial_error=math.nan,
            final_error=math.nan,
            iterations=0,
            time_s=0.0,
            status=Status.INIT_FAILED,
            method=method,
            init=init,
            init_time_s=time.perf_counter() - t0,
            message=_message(e),
        )
    init_time = time.perf_counter() - t0 if init is not Init.ODOMETRY else 0.0
    initial_error = _error(graph, start)

    t1 = time.perf_counter()
    try:
        if method is Method.ISAM2:
            values, iterations, elapsed, added = _isam2(
                pg, start, init, relinearize_threshold, relinearize_skip, isam2_extra_updates, time_limit_s
            )
            hit_limit = False
            if added < pg.num_poses:
                return PoseGraphResult(
                    values=values,
                    initial_error=initial_error,
                    final_error=math.nan,
                    iterations=iterations,
                    time_s=elapsed,
                    status=Status.TIME_LIMIT,
                    method=method,
                    init=init,
                    init_time_s=init_time,
                    message=f"stopped after {added} of {pg.num_poses} poses (time_limit_s={time_limit_s})",
                )
        else:
            values, iterations, elapsed = _batch(
                graph, start, method, max_iterations, relative_error_tol, absolute_error_tol
            )
            hit_limit = iterations >= max_iterations
    except _GTSAM_ERRORS as e:
        return PoseGraphResult(
            values=start,
            initial_error=initial_error,
            final_error=math.nan,
            iterations=0,
            time_s=time.perf_counter() - t1,
            status=Status.OPTIMIZER_FAILED,
            method=method,
            init=init,
            init_time_s=init_time,
            message=_message(e),
        )
    final_error = _error(graph, values)
    if not math.isfinite(final_error):
        status, message = Status.OPTIMIZER_FAILED, "the final error is not finite"
    elif method is not Method.ISAM2 and final_error > initial_error * (1.0 + 1e-9) + 1e-12:
        # (iSAM2 does not start from ``start`` as a whole, so its error is not compared with it.)
        status, message = Status.DIVERGED, f"the error rose from {initial_error:.6g} to {final_error:.6g}"
    elif hit_limit:
        status, message = Status.MAX_ITERATIONS, f"stopped after max_iterations={max_iterations}"
    else:
        status, message = Status.OK, ""
    return PoseGraphResult(
        values=values,
        initial_error=initial_error,
        final_error=final_error,
        iterations=iterations,
        time_s=elapsed,
        status=status,
        method=method,
        init=init,
        init_time_s=init_time,
        message=message,
    )


def _batch(
    graph: gtsam.NonlinearFactorGraph,
    start: gtsam.Values,
    method: Method,
    max_iterations: int,
    relative_error_tol: float,
    absolute_error_tol: float,
) -> tuple[gtsam.Values, int, float]:
    """One batch optimiser with gtsam's defaults but for the limits: (values, iterations, seconds)."""
    optimizer: gtsam.NonlinearOptimizer
    params: gtsam.NonlinearOptimizerParams
    if method is Method.LM:
        params = gtsam.LevenbergMarquardtParams()
    elif method is Method.GN:
        params = gtsam.GaussNewtonParams()
    else:
        params = gtsam.DoglegParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_error_tol)
    params.setAbsoluteErrorTol(absolute_error_tol)
    if isinstance(params, gtsam.LevenbergMarquardtParams):
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, start, params)
    elif isinstance(params, gtsam.GaussNewtonParams):
        optimizer = gtsam.GaussNewtonOptimizer(graph, start, params)
    else:
        optimizer = gtsam.DoglegOptimizer(graph, start, params)
    t0 = time.perf_counter()
    values = optimizer.optimize()
    return values, int(optimizer.iterations()), time.perf_counter() - t0


def _isam2(
    pg: PoseGraph,
    start: gtsam.Values,
    init: Init,
    relinearize_threshold: float,
    relinearize_skip: int,
    extra_updates: int,
    time_limit_s: float | None,
) -> tuple[gtsam.Values, int, float, int]:
    """Incremental iSAM2 in key order (``optimize_pose_graph``): (values, update calls, seconds, poses
    added). Stopped by the time limit, the values are ``start`` with the estimates of the poses added."""
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)  # not assignable in gtsam 4.3 (DESIGN, Measured)
    params.relinearizeSkip = relinearize_skip
    isam = gtsam.ISAM2(params)

    # Each edge joins the graph with its later pose, so that every factor's keys are known on arrival.
    arriving: dict[int, list[int]] = defaultdict(list)
    for i, e in enumerate(pg.edges):
        arriving[max(e.key1, e.key2)].append(i)
    keys = sorted(pg.initial.keys())
    prior = gauge_prior(pg)

    t0 = time.perf_counter()
    deadline = math.inf if time_limit_s is None else t0 + time_limit_s
    updates = 0
    for key in keys:
        if time.perf_counter() > deadline:
            partial = gtsam.Values(start)
            partial.update(isam.calculateEstimate())
            return partial, updates, time.perf_counter() - t0, updates
        factors = gtsam.NonlinearFactorGraph()
        if key == keys[0]:
            factors.add(prior)  # the gauge comes first: without it the first pose is unconstrained
        for i in arriving.get(key, ()):
            factors.add(pg.graph.at(i))
        guess = start.atPose3(key) if pg.is3d else start.atPose2(key)
        if init is Init.ODOMETRY and arriving.get(key):
            guess = _dead_reckon(isam, pg, arriving[key][0], key)
        new = gtsam.Values()
        new.insert(key, guess)
        isam.update(factors, new)
        updates += 1
    for _ in range(extra_updates):
        isam.update()
        updates += 1
    values = isam.calculateEstimate()
    return values, updates, time.perf_counter() - t0, len(keys)


def _dead_reckon(isam: gtsam.ISAM2, pg: PoseGraph, edge: int, key: int) -> Pose:
    """The new pose ``key`` from the current estimate of the other end of ``edge`` and its measurement."""
    e = pg.edges[edge]
    if isinstance(e.measured, gtsam.Pose3):
        if e.key2 == key:
            return isam.calculateEstimatePose3(e.key1).compose(e.measured)
        return isam.calculateEstimatePose3(e.key2).compose(e.measured.inverse())
    if e.key2 == key:
        return isam.calculateEstimatePose2(e.key1).compose(e.measured)
    return isam.calculateEstimatePose2(e.key2).compose(e.measured.inverse())
