"""Timed samples between two keyframe stamps: the integration steps and the reading of each step.

The IMU and odometry kinds integrate readings that are samples of a continuous signal (the simulator's
are its exact values at the sample times). Between samples the signal is taken as linear, so the reading
at a keyframe stamp that falls between two samples is interpolated; before the first sample or after the
last one (the stamp of the newest keyframe comes before the next sample arrives) the nearest reading is
held. The interval [t_i, t_j] is cut at the sample times inside it, and each step is integrated with the
reading at its midpoint (the mean of its two ends), which is second order in the step where the first
reading of the step alone (zero-order hold) is first order.

``step_weights`` returns the steps as a linear map of the readings, so that a kind can propagate the
readings' noise to first order exactly as the integration used them (a sample's noise enters the two
steps it borders).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors.kind import FactorError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def node_weights(t_ns: ArrayLike, nodes_ns: ArrayLike) -> FloatArray:
    """(n, N) weights W with ``W @ readings`` the readings at ``nodes_ns``: linear between the samples at
    ``t_ns`` (N,) that bracket a node, the nearest sample's reading outside them."""
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    nodes = np.asarray(nodes_ns, dtype=np.int64).reshape(-1)
    W = np.zeros((nodes.size, t.size))
    k = np.searchsorted(t, nodes, side="right") - 1  # the last sample at or before each node
    for m, (tau, i) in enumerate(zip(nodes.tolist(), k.tolist(), strict=True)):
        if i < 0:
            W[m, 0] = 1.0
        elif i == t.size - 1 or t[i] == tau:
            W[m, i] = 1.0
        else:
            # int nanoseconds until here, so that a stamp on a sample gives that sample exactly
            w = (tau - int(t[i])) / (int(t[i + 1]) - int(t[i]))
            W[m, i], W[m, i + 1] = 1.0 - w, w
    return W


def step_weights(t_ns: ArrayLike, t_i_ns: int, t_j_ns: int) -> tuple[FloatArray, FloatArray]:
    """(dt (S,) [s], M (S, N)): the steps of [t_i, t_j] cut at the sample times ``t_ns`` (N,) inside it,
    and the weights of each step's midpoint reading (``M @ readings``). Raises FactorError for no sample,
    samples out of time order or t_j <= t_i."""
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    if t.size == 0:
        raise FactorError("samples: at least one sample is needed between two keyframes")
    if t.size > 1 and np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise FactorError(f"samples[{k + 1}].t_ns: samples must be in strictly increasing time order")
    if t_j_ns <= t_i_ns:
        raise FactorError(f"t_j_ns ({t_j_ns}) must be after t_i_ns ({t_i_ns})")
    inside = t[(t > t_i_ns) & (t < t_j_ns)]
    nodes = np.concatenate([[t_i_ns], inside, [t_j_ns]]).astype(np.int64)
    W = node_weights(t, nodes)
    dt = np.diff(nodes).astype(np.float64) * 1e-9
    return dt, 0.5 * (W[:-1] + W[1:])
