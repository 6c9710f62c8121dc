"""What the backend gives iSAM2 and remembers of it: one update's batch, the ledger of factors in the
smoother, and the priors the graph holds over the whole map.

iSAM2 names a factor by its index in the smoother (``ISAM2Result.getNewFactorsIndices``) and removes
it by that index (``ISAM2UpdateParams.removeFactorIndices``). The ledger maps each factor's name to
its index and to the variables it constrains, so that every factor on a variable can be removed when
the variable leaves the window, whatever its kind.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TypeVar

import gtsam
import numpy as np
from numpy.typing import NDArray

from slam_service.backend.factors import FactorKind, FactorName

FloatArray = NDArray[np.float64]
M = TypeVar("M")


@dataclass
class Batch:
    """The new values and factors of one iSAM2 update (with each factor's name and keys), and the
    smoother indices of the factors it removes."""

    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    names: list[FactorName] = field(default_factory=list)
    keys: list[tuple[int, ...]] = field(default_factory=list)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    remove: list[int] = field(default_factory=list)

    def add(self, kind: FactorKind[M], m: M) -> None:
        """Add the factor of measurement ``m`` of ``kind``."""
        self.graph.add(kind.factor(m))
        self.names.append(kind.name(m))
        self.keys.append(kind.keys(m))


class FactorLedger:
    """The smoother index of every named factor in the smoother, and the factors on each variable."""

    def __init__(self) -> None:
        self._index: dict[FactorName, tuple[int, tuple[int, ...]]] = {}
        self._on: dict[int, dict[FactorName, None]] = {}

    def record(self, batch: Batch, indices: list[int]) -> None:
        """The batch went into the smoother, its factors at ``indices`` (in the batch's order)."""
        for name, keys, i in zip(batch.names, batch.keys, indices, strict=True):
            self._index[name] = (int(i), keys)
            for key in keys:
                self._on.setdefault(key, {})[name] = None

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __len__(self) -> int:
        return len(self._index)

    def pop(self, name: FactorName) -> int | None:
        """Forget the factor ``name``; its smoother index (None if it is not in the smoother)."""
        entry = self._index.pop(name, None)
        if entry is None:
            return None
        i, keys = entry
        for key in keys:
            on = self._on.get(key)
            if on is not None:
                on.pop(name, None)
        return i

    def pop_on(self, key: int) -> list[int]:
        """Forget every factor on variable ``key``; their smoother indices, oldest first."""
        names = list(self._on.pop(key, {}))
        return [i for i in (self.pop(name) for name in names) if i is not None]

    def names_on(self, key: int) -> list[FactorName]:
        """The names of the factors on variable ``key``, oldest first."""
        return list(self._on.get(key, {}))


@dataclass
class GraphPriors:
    """The priors of the graph over the whole map (a bundle adjustment of the map uses them too)."""

    keyframes: dict[int, tuple[FloatArray, FloatArray]] = field(default_factory=dict)  # kf -> (T_w_c, sigmas)
    scale: tuple[int, int, float, float] | None = None  # mono: (kf_a, kf_b, distance, sigma)
    landmarks: dict[int, list[tuple[FloatArray, float]]] = field(default_factory=dict)  # j -> [(p_w, sigma)]
