"""Pose-graph optimisation against gtsam 4.3.0's reference run (../shared/data/pose_graphs/EXPECTED.md),
batch LM as the oracle of iSAM2, Gauss-Newton and Dogleg, and finite differences of the error at the
optimum (notes 6.1-6.2)."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

from slam_service.backend.g2o import PoseGraph, load_pose_graph
from slam_service.backend.pose_graph import (
    Init,
    Method,
    PoseGraphOptionsError,
    Status,
    applicable_inits,
    graph_with_prior,
    lowest_key,
    optimize_pose_graph,
)

PG = Path("pose_graphs")
SMALL = {  # file -> is3d
    "gtsam/toyExample.g2o": True,
    "gtsam/pose2example.txt": False,
    "gtsam/pose3example.txt": True,
    "gtsam/pose3example-grid.txt": True,
    "gtsam/pose3example-offdiagonal.txt": True,
    "gtsam/pose3Localizationexample.txt": True,
    "gtsam/noisyToyGraph.txt": False,
    "gtsam/optimizedNoisyToyGraph.txt": False,
    "gtsam/Klaus3.g2o": True,
    "gtsam/w100.graph": False,
    "se-sync/smallGrid3D.g2o": True,
    "se-sync/tinyGrid3D.g2o": True,
    "factrs/M3500.g2o": False,
}
_EXPECTED_INIT = {"odometry": Init.ODOMETRY, "chordal": Init.CHORDAL, "LAGO": Init.LAGO}


def expected_lm(shared_data: Path) -> dict[tuple[str, Init], dict[str, float]]:
    """EXPECTED.md's batch LM table: (file, init) -> initial / final error and iterations."""
    rows: dict[tuple[str, Init], dict[str, float]] = {}
    text = (shared_data / PG / "EXPECTED.md").read_text()
    table = text.split("## Batch LM", 1)[1].split("Notes on individual files", 1)[0]
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 11 and cells[4] in _EXPECTED_INIT and cells[5]:
            rows[(cells[0], _EXPECTED_INIT[cells[4]])] = {
                "initial": float(cells[5]),
                "final": float(cells[6]),
                "iterations": float(cells[7]),
            }
    return rows


def expected_isam2(shared_data: Path) -> dict[str, float]:
    """EXPECTED.md's iSAM2 table: file -> error after the 5 extra updates."""
    text = (shared_data / PG / "EXPECTED.md").read_text().split("## Incremental ISAM2 vs batch LM", 1)[1]
    out = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 9 and cells[0].endswith(".g2o"):
            out[cells[0]] = float(cells[5])
    return out


@pytest.fixture(scope="module")
def graphs(shared_data: Path) -> dict[str, PoseGraph]:
    return {name: load_pose_graph(shared_data / PG / name) for name in SMALL}


CASES = [(name, init) for name, is3d in SMALL.items() for init in applicable_inits(is3d)]


@pytest.mark.parametrize(("name", "init"), CASES)
def test_lm_reproduces_expected(
    shared_data: Path, graphs: dict[str, PoseGraph], name: str, init: Init
) -> None:
    pg = graphs[name]
    assert pg.is3d is SMALL[name]
    want = expected_lm(shared_data)[(name, init)]
    r = optimize_pose_graph(pg, "lm", init)
    assert r.status is Status.OK and r.method is Method.LM and r.init is init
    assert r.initial_error == pytest.approx(want["initial"], rel=1e-4, abs=1e-10)
    assert r.final_error == pytest.approx(want["final"], rel=1e-4, abs=1e-10)
    assert r.iterations == want["iterations"]
    # The reported error is the graph error with the prior, of the values returned.
    assert r.final_error == graph_with_prior(pg).error(r.values)


@pytest.mark.parametrize(
    ("name", "init"), [("gtsam/w100.graph", Init.ODOMETRY), ("se-sync/smallGrid3D.g2o", Init.CHORDAL)]
)
def test_isam2_equals_batch_lm(graphs: dict[str, PoseGraph], name: str, init: Init) -> None:
    pg = graphs[name]
    lm = optimize_pose_graph(pg, Method.LM, init)
    isam = optimize_pose_graph(pg, Method.ISAM2, init)
    assert isam.status is Status.OK
    assert isam.iterations == pg.num_poses + 5  # one update per pose, then the extra updates
    assert isam.final_error == pytest.approx(lm.final_error, rel=1e-3)
    assert isam.final_error >= lm.final_error * (1 - 1e-9)  # LM's is the minimum


def test_isam2_reproduces_expected_m3500(shared_data: Path, graphs: dict[str, PoseGraph]) -> None:
    r = optimize_pose_graph(graphs["factrs/M3500.g2o"], "isam2", "odometry")
    want = expected_isam2(shared_data)["factrs/M3500.g2o"]
    assert r.final_error == pytest.approx(want, rel=1e-4)


@pytest.mark.parametrize(
    "name",
    ["gtsam/pose2example.txt", "gtsam/w100.graph", "gtsam/pose3example-grid.txt", "se-sync/smallGrid3D.g2o"],
)
@pytest.mark.parametrize("method", [Method.GN, Method.DOGLEG])
def test_gauss_newton_and_dogleg_reach_lm_minimum(
    graphs: dict[str, PoseGraph], name: str, method: Method
) -> None:
    pg = graphs[name]
    lm = optimize_pose_graph(pg, Method.LM)
    r = optimize_pose_graph(pg, method)
    assert r.status is Status.OK
    assert r.final_error == pytest.approx(lm.final_error, rel=1e-6)
    # Run to (numerical) convergence, both reach the same poses, not just the same cost.
    lm = optimize_pose_graph(pg, Method.LM, relative_error_tol=1e-12, absolute_error_tol=1e-12)
    r = optimize_pose_graph(pg, method, relative_error_tol=1e-12, absolute_error_tol=1e-12)
    assert r.final_error == pytest.approx(lm.final_error, rel=1e-10)
    for k in pg.initial.keys():
        a = r.values.atPose3(k).matrix() if pg.is3d else r.values.atPose2(k).matrix()
        b = lm.values.atPose3(k).matrix() if pg.is3d else lm.values.atPose2(k).matrix()
        np.testing.assert_allclose(a, b, atol=1e-6)


def numerical_gradient(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, dim: int) -> np.ndarray:
    """Central differences of graph.error along each tangent direction of every pose."""
    keys = sorted(values.keys())
    h = 1e-6
    grad = np.zeros((len(keys), dim))
    for i, k in enumerate(keys):
        for j in range(dim):
            errs = []
            for sign in (1.0, -1.0):
                delta = gtsam.VectorValues()
                for kk in keys:
                    v = np.zeros(dim)
                    if kk == k:
                        v[j] = sign * h
                    delta.insert(kk, v)
                errs.append(graph.error(values.retract(delta)))
            grad[i, j] = (errs[0] - errs[1]) / (2 * h)
    return grad


@pytest.mark.parametrize("name", ["gtsam/pose2example.txt", "gtsam/pose3example.txt"])
def test_optimum_has_zero_gradient(graphs: dict[str, PoseGraph], name: str) -> None:
    """Independent of gtsam's solver: at the returned values the error is stationary."""
    pg = graphs[name]
    graph = graph_with_prior(pg)
    dim = 6 if pg.is3d else 3
    r = optimize_pose_graph(pg, Method.LM, relative_error_tol=1e-12, absolute_error_tol=1e-12)
    g0 = np.linalg.norm(numerical_gradient(graph, pg.initial, dim))
    g1 = np.linalg.norm(numerical_gradient(graph, r.values, dim))
    assert g1 < 1e-6 * g0


def test_gauge_prior_holds_lowest_key_at_its_initial_value(
    graphs: dict[str, PoseGraph], tmp_path: Path
) -> None:
    klaus = graphs["gtsam/Klaus3.g2o"]  # the only file whose first pose is not the identity
    key = lowest_key(klaus)
    assert not klaus.initial.atPose3(key).equals(gtsam.Pose3(), 1e-3)
    assert graph_with_prior(klaus).size() == klaus.graph.size() + 1
    assert graph_with_prior(klaus).error(klaus.initial) == pytest.approx(klaus.graph.error(klaus.initial))
    r = optimize_pose_graph(klaus)
    np.testing.assert_allclose(r.values.atPose3(key).matrix(), klaus.initial.atPose3(key).matrix(), atol=1e-2)

    # Keys need not start at 0: the prior goes on the lowest one.
    path = tmp_path / "from7.g2o"
    path.write_text(
        "VERTEX_SE2 9 2 0 0\nVERTEX_SE2 7 0 0 0\nVERTEX_SE2 8 1 0 0\n"
        "EDGE_SE2 7 8 1 0 0 1 0 0 1 0 1\nEDGE_SE2 8 9 1 0 0 1 0 0 1 0 1\nEDGE_SE2 7 9 2.1 0 0 1 0 0 1 0 1\n"
    )
    pg = load_pose_graph(path)
    assert lowest_key(pg) == 7
    r = optimize_pose_graph(pg, "gn")
    assert r.status is Status.OK
    np.testing.assert_allclose(r.values.atPose2(7).translation(), [0.0, 0.0], atol=1e-3)
    # Closed form (isotropic unit weights on a line): the loop error 0.1 is shared by the three edges.
    assert r.values.atPose2(9).x() == pytest.approx(2.0 + 0.1 * 2 / 3, abs=1e-4)


DISCONNECTED = """VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1
VERTEX_SE3:QUAT 1 1 0 0 0 0 0 1
VERTEX_SE3:QUAT 2 5 0 0 0 0 0 1
VERTEX_SE3:QUAT 3 6 0 0 0 0 0 1
EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1
EDGE_SE3:QUAT 2 3 1.1 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1
"""


@pytest.mark.parametrize(
    ("method", "init", "status"),
    [
        (Method.LM, Init.CHORDAL, Status.INIT_FAILED),  # chordal: indeterminant system, like cubicle.g2o
        (Method.GN, Init.ODOMETRY, Status.OPTIMIZER_FAILED),
        (Method.DOGLEG, Init.ODOMETRY, Status.OPTIMIZER_FAILED),
        (Method.ISAM2, Init.ODOMETRY, Status.OPTIMIZER_FAILED),
    ],
)
def test_gtsam_runtime_errors_become_a_status(
    tmp_path: Path, method: Method, init: Init, status: Status
) -> None:
    """Two components and one prior: the second component is unconstrained; GTSAM raises RuntimeError."""
    path = tmp_path / "two_parts.g2o"
    path.write_text(DISCONNECTED)
    r = optimize_pose_graph(load_pose_graph(path), method, init)
    assert r.status is status
    assert "RuntimeError" in r.message and "Indeterminate" in r.message
    assert math.isnan(r.final_error)
    assert r.values.size() == 4


def test_lm_damping_copes_with_the_disconnected_graph(tmp_path: Path) -> None:
    path = tmp_path / "two_parts.g2o"
    path.write_text(DISCONNECTED)
    r = optimize_pose_graph(load_pose_graph(path), Method.LM)
    assert r.status is Status.OK and r.final_error < 1e-12


def test_lago_on_full_information_is_an_init_failure(tmp_path: Path) -> None:
    """gtsam's LAGO accepts diagonal noise only (EXPECTED.md: most SE-Sync 2D files)."""
    path = tmp_path / "full_info.g2o"
    path.write_text(
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 1 1 1.5\n"
        "EDGE_SE2 0 1 1 0 0 10 1 0 10 0 10\nEDGE_SE2 1 2 0 1 1.5 10 1 0 10 0 10\n"
        "EDGE_SE2 2 0 -1 1 -1.5 10 0 0 10 0 10\n"
    )
    pg = load_pose_graph(path)
    r = optimize_pose_graph(pg, Method.LM, Init.LAGO)
    assert r.status is Status.INIT_FAILED
    assert "ValueError" in r.message and "diagonal" in r.message
    assert math.isnan(r.initial_error) and math.isnan(r.final_error)
    assert optimize_pose_graph(pg, Method.LM, Init.ODOMETRY).status is Status.OK


def test_iteration_limit_is_reported(graphs: dict[str, PoseGraph]) -> None:
    r = optimize_pose_graph(graphs["gtsam/pose3example.txt"], Method.LM, max_iterations=2)  # needs 7
    assert r.status is Status.MAX_ITERATIONS and r.iterations == 2
    assert r.final_error < r.initial_error


def test_bad_options(graphs: dict[str, PoseGraph]) -> None:
    pg2, pg3 = graphs["gtsam/pose2example.txt"], graphs["gtsam/toyExample.g2o"]
    with pytest.raises(PoseGraphOptionsError, match="unknown method 'newton'"):
        optimize_pose_graph(pg2, "newton")
    with pytest.raises(PoseGraphOptionsError, match="unknown initialisation 'random'"):
        optimize_pose_graph(pg2, "lm", "random")
    with pytest.raises(
        PoseGraphOptionsError, match=r"chordal does not apply to a 2D graph \(odometry, lago\)"
    ):
        optimize_pose_graph(pg2, "lm", "chordal")
    with pytest.raises(PoseGraphOptionsError, match="lago does not apply to a 3D graph"):
        optimize_pose_graph(pg3, "gn", "lago")
    with pytest.raises(PoseGraphOptionsError, match="max_iterations must be >= 1"):
        optimize_pose_graph(pg3, max_iterations=0)
    with pytest.raises(ValueError, match="relative_error_tol"):  # PoseGraphOptionsError is a ValueError
        optimize_pose_graph(pg3, relative_error_tol=math.nan)


def test_isam2_time_limit_stops_adding_poses(graphs: dict[str, PoseGraph]) -> None:
    pg = graphs["factrs/M3500.g2o"]
    r = optimize_pose_graph(pg, Method.ISAM2, time_limit_s=0.05)  # the whole run takes seconds
    assert r.status is Status.TIME_LIMIT and "of 3500 poses" in r.message
    assert 0 < r.iterations < pg.num_poses
    assert math.isnan(r.final_error) and r.values.size() == pg.num_poses


def test_isam2_relinearize_skip(graphs: dict[str, PoseGraph]) -> None:
    """gtsam's default skip (10) relinearises less often; on w100 it still reaches LM's minimum."""
    pg = graphs["gtsam/w100.graph"]
    lm = optimize_pose_graph(pg, Method.LM)
    r = optimize_pose_graph(pg, Method.ISAM2, relinearize_skip=10)
    assert r.status is Status.OK
    assert r.final_error == pytest.approx(lm.final_error, rel=1e-3)
    with pytest.raises(PoseGraphOptionsError, match="relinearize_skip must be >= 1"):
        optimize_pose_graph(pg, Method.ISAM2, relinearize_skip=0)
    with pytest.raises(PoseGraphOptionsError, match="time_limit_s must be > 0"):
        optimize_pose_graph(pg, Method.ISAM2, time_limit_s=0.0)
