"""Sampling the tracking vertices (paper section 4.3, "Stochastic sampling").

Coverage rules
--------------
* Only *surface* vertices (``BodyModel.surface_mask``: not hidden inside
  another tube) and only those at least ``min_junction_distance`` from another
  tube (``BodyModel.junction_distance``) are candidates, which keeps samples
  away from the armpits and the crotch ("avoiding points close to the axil").
* The soles (foot vertices whose build-pose normal points down, ``n_z <
  -sole_normal``) are no candidates: no camera sees a sole, and on the floor
  the hull ends at the working volume's lowest voxel layer, whose centres lie
  half a voxel above the floor, so sole samples only lift the feet.
* Each body part gets a quota (default: 5-15 per limb part as in the paper's
  experiments, more on the torso, see :data:`DEFAULT_QUOTAS`).
* Within a part the draw is stratified along the part
  (``BodyModel.part_fraction``): the candidates are sorted from the proximal
  to the distal end and cut into ``quota`` runs of equal size, and one vertex
  is drawn uniformly from each run, so every sample set spans the whole part
  (a hand sample in every set, however the rest of the arm is carved away).

Two samplers share the :class:`Sampler` interface:

* :class:`StochasticSampler` draws a new set at every call (SMD, one per
  iteration), from the caller's seeded ``numpy.random.Generator``;
* :class:`DeterministicSampler` draws once per set of parts and returns the
  same vertices afterwards (the paper's deterministic baseline and LM; "the
  initial choice of the tracking vertices is stochastic, whereafter all
  points are kept fixed").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from workers.tracker.mesh import PARTS, vertex_normals
from workers.tracker.model import BodyModel

I64 = NDArray[np.int64]

#: Samples per body part at every draw.
DEFAULT_QUOTAS: dict[str, int] = {
    "torso": 24, "head": 8,
    "l_upper_arm": 8, "l_forearm": 8, "l_hand": 6,
    "r_upper_arm": 8, "r_forearm": 8, "r_hand": 6,
    "l_thigh": 10, "l_shank": 10, "l_foot": 6,
    "r_thigh": 10, "r_shank": 10, "r_foot": 6,
}

#: The parts of the hierarchical stages (section 4.4: "first fixing the torso").
TORSO_PARTS: tuple[str, ...] = ("torso",)
LIMB_PARTS: tuple[str, ...] = tuple(p for p in PARTS if p != "torso")


@dataclass(frozen=True)
class SamplingRules:
    """Coverage rules of the tracking-vertex samples.

    Attributes
    ----------
    quotas : mapping of part name to int
        Samples per body part (parts left out get none).
    min_junction_distance : float
        Candidates lie at least this far (metres, build pose) from another tube.
    sole_normal : float or None
        Foot vertices whose build-pose unit normal has z below ``-sole_normal``
        (the soles) are no candidates; None keeps them.
    """

    quotas: Mapping[str, int] = field(default_factory=lambda: dict(DEFAULT_QUOTAS))
    min_junction_distance: float = 0.03
    sole_normal: float | None = 0.5

    def __post_init__(self) -> None:
        for name, q in self.quotas.items():
            if name not in PARTS:
                raise ValueError(f"unknown body part {name!r} in quotas")
            if int(q) != q or q < 0:
                raise ValueError(f"quota of {name} must be a non-negative integer, got {q}")
        if not self.min_junction_distance >= 0.0:
            raise ValueError("min_junction_distance must be non-negative")

    def with_quota(self, parts: Sequence[str], quota: int) -> SamplingRules:
        """These rules with the quota of ``parts`` set to ``quota``."""
        q = dict(self.quotas)
        for p in parts:
            q[p] = quota
        return SamplingRules(q, self.min_junction_distance, self.sole_normal)


class Sampler(Protocol):
    """Draws tracking vertices for a set of body parts."""

    def draw(self, rng: np.random.Generator, parts: Sequence[str]) -> I64:
        """Vertex indices (N,) on ``parts``."""
        ...


class StochasticSampler:
    """A new stratified sample at every :meth:`draw` (see the module docstring).

    Parameters
    ----------
    model : BodyModel
    rules : SamplingRules, optional
    """

    def __init__(self, model: BodyModel, rules: SamplingRules | None = None) -> None:
        self.rules = rules or SamplingRules()
        ok = model.surface_mask & (model.junction_distance >= self.rules.min_junction_distance)
        part = model.part_of_vertex
        if self.rules.sole_normal is not None:
            normals = vertex_normals(model.build_vertices, model.faces)
            feet = np.isin(part, [PARTS.index("l_foot"), PARTS.index("r_foot")])
            ok = ok & ~(feet & (normals[:, 2] < -self.rules.sole_normal))
        frac = model.part_fraction
        self._runs: dict[str, tuple[I64, I64, I64]] = {}
        self._plans: dict[tuple[str, ...], tuple[I64, I64, I64]] = {}
        for i, name in enumerate(PARTS):
            quota = int(self.rules.quotas.get(name, 0))
            ids = np.flatnonzero(ok & (part == i)).astype(np.int64)
            if quota == 0 or ids.size == 0:
                self._runs[name] = (ids, np.zeros(0, np.int64), np.zeros(0, np.int64))
                continue
            ids = ids[np.argsort(frac[ids], kind="stable")]
            quota = min(quota, ids.size)
            edges = np.round(np.linspace(0, ids.size, quota + 1)).astype(np.int64)
            self._runs[name] = (ids, edges[:-1], edges[1:])

    def candidates(self, part: str) -> I64:
        """All candidate vertices of ``part`` (sorted proximal to distal)."""
        return self._runs[part][0]

    def quota(self, part: str) -> int:
        """Samples drawn on ``part`` per call."""
        return int(self._runs[part][1].size)

    def plan(self, parts: tuple[str, ...]) -> tuple[I64, I64, I64]:
        """The stratified runs of ``parts``: candidate ids (K,) and each run's start and
        width (R,) into them; :meth:`draw` takes ``ids[start + floor(u * width)]``."""
        plan = self._plans.get(parts)
        if plan is None:
            ids: list[I64] = [np.zeros(0, np.int64)]
            lo: list[I64] = [np.zeros(0, np.int64)]
            width: list[I64] = [np.zeros(0, np.int64)]
            offset = 0
            for name in parts:
                if name not in self._runs:
                    raise ValueError(f"unknown body part {name!r}")
                part_ids, start, stop = self._runs[name]
                ids.append(part_ids)
                lo.append(start + offset)
                width.append(stop - start)
                offset += part_ids.size
            plan = (np.concatenate(ids).astype(np.int64), np.concatenate(lo).astype(np.int64),
                    np.concatenate(width).astype(np.int64))
            self._plans[parts] = plan
        return plan

    def draw(self, rng: np.random.Generator, parts: Sequence[str]) -> I64:
        """One vertex per run of every part in ``parts``; (N,) int64."""
        ids, lo, width = self.plan(tuple(parts))
        # One uniform per run, scaled into the run (a single generator call).
        offsets = (rng.random(lo.size) * width).astype(np.int64)
        return ids[lo + np.minimum(offsets, width - 1)]


class DeterministicSampler:
    """Draws once per set of parts (stochastically), then always returns that sample."""

    def __init__(self, model: BodyModel, rules: SamplingRules | None = None) -> None:
        self._inner = StochasticSampler(model, rules)
        self._fixed: dict[tuple[str, ...], I64] = {}

    @property
    def rules(self) -> SamplingRules:
        """The coverage rules."""
        return self._inner.rules

    def draw(self, rng: np.random.Generator, parts: Sequence[str]) -> I64:
        """The fixed sample of ``parts`` (drawn from ``rng`` at the first call)."""
        key = tuple(parts)
        if key not in self._fixed:
            self._fixed[key] = self._inner.draw(rng, key)
        return self._fixed[key]

    def reset(self) -> None:
        """Forget the fixed samples (the next draw picks new ones)."""
        self._fixed.clear()


__all__ = ["DEFAULT_QUOTAS", "LIMB_PARTS", "TORSO_PARTS", "DeterministicSampler", "Sampler",
           "SamplingRules", "StochasticSampler"]
