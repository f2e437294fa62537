"""The fitted motion of a result: per state the model's nodes and surfaces, in cycle order.

:func:`fitted_motion` rebuilds, for each state of a fit result, the problem its best
run (the lowest final E_RMS summed over the organs, :func:`respfit.results.best_run`)
was fitted on, and runs the model at that run's best parameters:
:class:`StateMotion` holds the deformed tetrahedral nodes and prepared-surface
vertices (world LPS mm) and each vertex's distance to the state's segmented surface,
fitted and with no motion.

**The cycle.** States are ordered as the bundle lists them (the order ``prepare`` was
given: the phases of a 4D CT in order), the reference first. State ``s`` sits at the
cycle fraction ``t_s = (its position in the bundle's states) / (number of states)``:
for a ten-phase 4D CT, phase k at k / 10; for a breath-hold pair, inhale at 0 and
exhale at 1/2. The cycle closes on the reference at ``t = 1``.

**Frames** (:func:`frame_weights`): a frame is a set of weights over the fitted
states, the motion at the frame being ``sum_s w_s * (x_s - X)`` (nodes and surface
vertices alike; the reference has no displacement). The states themselves are one-hot
frames; ``n`` frames over the cycle, at ``t = f / n``, take the weights of a periodic
cubic spline through the states (scipy's ``CubicSpline``, ``bc_type="periodic"``), so
the motion between phases is smooth (twice continuously differentiable) and passes
through every fitted state exactly. The same weights drive the glTF animation, the
ParaView series, the fields per frame and the browser view.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True, eq=False)
class StateMotion:
    """One fitted state: ``state``, ``time`` (cycle fraction), the ``record`` of its
    best run, ``params`` (15,), ``nodes`` organ -> (N, 3) deformed tetrahedral nodes,
    ``vertices`` organ -> (n, 3) deformed surface vertices (world mm), ``error_mm`` and
    ``no_motion_error_mm`` organ -> (n,) each vertex's distance to the state's
    segmented surface (NaN where the field-of-view rule leaves it out)."""

    state: str
    time: float
    record: dict
    params: np.ndarray
    nodes: dict
    vertices: dict
    error_mm: dict
    no_motion_error_mm: dict


@dataclass(frozen=True, eq=False)
class FittedMotion:
    """The motion of a fit: ``patient`` (the loaded bundle), ``organs`` (the model's
    organs, in its order), ``rest_nodes`` / ``tets`` / ``surfaces`` of the reference
    (organ -> (N, 3), (T, 4), :class:`respfit.geometry.Surface`), ``embeddings``,
    ``states`` (:class:`StateMotion`, in cycle order), ``reference`` and
    ``result_path``."""

    patient: object
    organs: tuple
    rest_nodes: dict
    tets: dict
    surfaces: dict
    embeddings: dict
    states: tuple
    reference: str
    result_path: str

    @property
    def state_names(self) -> tuple:
        return tuple(s.state for s in self.states)

    def nodes_at(self, weights) -> dict:
        """organ -> (N, 3) node positions of the frame ``weights`` (n_states,)."""
        return {o: self.rest_nodes[o] + sum(w * (s.nodes[o] - self.rest_nodes[o])
                                            for w, s in zip(weights, self.states)) for o in self.organs}

    def vertices_at(self, weights) -> dict:
        """organ -> (n, 3) surface vertices of the frame ``weights`` (n_states,)."""
        rest = {o: self.surfaces[o].vertices for o in self.organs}
        return {o: rest[o] + sum(w * (s.vertices[o] - rest[o]) for w, s in zip(weights, self.states))
                for o in self.organs}

    def outside_mm(self) -> float:
        """How far the reference surface vertices lie outside their tetrahedra, at most
        (mm): the distance to the embedding tetrahedron's clipped-coordinate point."""
        out = 0.0
        for o in self.organs:
            emb, tets, nodes = self.embeddings[o], self.tets[o], self.rest_nodes[o]
            clipped = np.clip(emb.bary, 0.0, None)
            clipped /= clipped.sum(axis=1, keepdims=True)
            inside = np.einsum("nk,nkd->nd", clipped, nodes[tets[emb.tet]])
            out = max(out, float(np.linalg.norm(self.surfaces[o].vertices - inside, axis=1).max(initial=0.0)))
        return out


def fitted_motion(result_path: str | os.PathLike, *, states=None, bundle: str | os.PathLike | None = None
                  ) -> FittedMotion:
    """The motion of the fit ``result_path`` (respfit-fit/2), for ``states`` (names;
    None: every fitted state), each at its best run; ``bundle`` replaces the recorded
    bundle path (a moved bundle; its manifest must be the recorded one)."""
    from dataclasses import replace

    from ..problem import ProblemSpec, build_problem
    from ..results import load_result, pick_run

    result = load_result(result_path)
    fitted = list(dict.fromkeys(r["state"] for r in result["runs"]))
    if not fitted:
        raise InputError(f"{result_path}: has no runs to export (the fit ended before its first run finished)")
    wanted = fitted if states is None else list(dict.fromkeys(states))
    for s in wanted:
        if s not in fitted:
            raise InputError(f"--state {s}: {result_path} has no run of state {s!r}; its states are {', '.join(fitted)}")
    problems = {}
    for s in wanted:
        record = pick_run(result, state=s, source=str(result_path))
        spec = ProblemSpec.from_dict(record["problem"], source=f"{result_path} run {record['run']}")
        if bundle is not None:
            spec = replace(spec, bundle=str(bundle))
        problems[s] = (build_problem(spec), record)
    first = next(iter(problems.values()))[0]
    patient, model = first.patient, first.model
    order = list(patient.states)
    motions = []
    for s in sorted(wanted, key=order.index):
        problem, record = problems[s]
        params = np.asarray(record["best_vector"], dtype=np.float64)
        sim = problem.model.run(params)
        after, before = problem.error_surfaces(params), problem.error_surfaces(None)
        motions.append(StateMotion(
            state=s, time=order.index(s) / len(order), record=record, params=params,
            nodes={o: np.asarray(sim.nodes[o]) for o in model.organs},
            vertices={o: np.asarray(sim.surfaces[o]) for o in model.organs},
            error_mm={o: np.asarray(after[o][1], dtype=np.float64) for o in model.organs},
            no_motion_error_mm={o: np.asarray(before[o][1], dtype=np.float64) for o in model.organs}))
    return FittedMotion(
        patient=patient, organs=tuple(model.organs),
        rest_nodes={o: model.tetmeshes[o].nodes for o in model.organs},
        tets={o: model.tetmeshes[o].tets for o in model.organs},
        surfaces={o: model.surfaces[o] for o in model.organs},
        embeddings={o: model.embeddings[o] for o in model.organs},
        states=tuple(motions), reference=patient.reference, result_path=str(result_path))


def state_weights(n_states: int) -> np.ndarray:
    """(n_states, n_states) the one-hot frames of the states themselves."""
    return np.eye(n_states)


def frame_weights(times, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """``(t, weights)``: ``n_frames`` frame times over one cycle (``f / n_frames``) and
    their weights (n_frames, n_states) over states at cycle fractions ``times``
    (increasing, in (0, 1)), from a periodic cubic spline through the states and the
    reference (zero weights) at 0 and 1."""
    from scipy.interpolate import CubicSpline

    times = np.asarray(times, dtype=np.float64)
    if n_frames < 2:
        raise InputError(f"--frames: expected at least 2 frames over the cycle, got {n_frames}")
    if not len(times) or times[0] <= 0 or times[-1] >= 1 or np.any(np.diff(times) <= 0):
        raise InputError(f"frames: state times must increase within (0, 1), got {times.tolist()}")
    knots = np.concatenate([[0.0], times, [1.0]])
    values = np.vstack([np.zeros(len(times)), np.eye(len(times)), np.zeros(len(times))])
    spline = CubicSpline(knots, values, axis=0, bc_type="periodic")
    t = np.arange(n_frames) / n_frames
    return t, spline(t)
