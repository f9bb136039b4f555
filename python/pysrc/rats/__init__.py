"""The RATS engine from Python: scenarios, closed-loop resections, plans, crater fits and
sweeps of OCT-guided robotic laser resection.

Every function calls the same Rust engine code as the ``rats`` command line, and releases
the GIL while the engine works, so a ``ThreadPoolExecutor`` (or a process pool, or a Dask
cluster: see ``rats.cluster``) runs many at once.

>>> import rats
>>> r = rats.run("square_well", seed=1)            # doctest: +SKIP
>>> r.metrics["iou"], r.surfaces["final"].shape    # doctest: +SKIP
(0.78..., (60, 60))

Units are the engine's: millimetres, seconds, joules, radians (fields say when a value is
in degrees or percent: ``tilt_max_deg``, ``duty_pct``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from . import _rats
from ._rats import RatsError, Scenario, ScenarioError, __version__, builtin_scenarios

__all__ = [
    "Grid",
    "RatsError",
    "RunResult",
    "Scenario",
    "ScenarioError",
    "__version__",
    "builtin_scenarios",
    "fit",
    "load_scenario",
    "plan",
    "roi",
    "run",
    "simulate_camera",
    "summarize_sweep",
    "sweep",
    "sweep_runs",
    "synth_crater",
]

ScenarioLike = Union[Scenario, str, "os.PathLike[str]"]

#: The surfaces a run returns, each an ``(ny, nx)`` float32 array of heights (mm) on the
#: run's grid: the initial surface, the objective (target) and the constraint (``-inf``
#: where there is none), the constraint the planner planned against (scan bounds
#: included), the planner's prediction (its belief after the last shot) and the true
#: final surface.
SURFACES = ("initial", "objective", "constraint", "plan_constraint", "predicted", "final")


@dataclasses.dataclass(frozen=True)
class Grid:
    """A run's heightfield grid: ``nx × ny`` cells of ``spacing_mm``, cell ``(0, 0)``
    centred at ``origin_mm``. Arrays on it are indexed ``[iy, ix]``."""

    nx: int
    ny: int
    spacing_mm: float
    origin_mm: Tuple[float, float]

    @property
    def x_mm(self) -> np.ndarray:
        """Cell centres along x (mm), length ``nx``."""
        return self.origin_mm[0] + self.spacing_mm * np.arange(self.nx)

    @property
    def y_mm(self) -> np.ndarray:
        """Cell centres along y (mm), length ``ny``."""
        return self.origin_mm[1] + self.spacing_mm * np.arange(self.ny)

    @property
    def extent_mm(self) -> Tuple[float, float, float, float]:
        """``(left, right, bottom, top)`` cell edges, for ``matplotlib.imshow(extent=…,
        origin="lower")``."""
        h = 0.5 * self.spacing_mm
        return (
            float(self.x_mm[0] - h),
            float(self.x_mm[-1] + h),
            float(self.y_mm[0] - h),
            float(self.y_mm[-1] + h),
        )

    @classmethod
    def _of(cls, d: Mapping[str, Any]) -> "Grid":
        return cls(int(d["nx"]), int(d["ny"]), float(d["spacing_mm"]), tuple(d["origin_mm"]))


@dataclasses.dataclass(frozen=True)
class RunResult:
    """One closed-loop resection.

    - ``metrics``: the object ``rats run --json`` prints (``iou``, ``overcut_pct``,
      ``undercut_pct``, ``rmse_mm``, ``shots``, ``stop_reason``, …).
    - ``grid``: the grid of every surface.
    - ``surfaces``: the ``SURFACES`` by name, ``(ny, nx)`` float32 arrays (mm); ``final``
      is None when the world had no truth to report.
    - ``shots``: ``(N, 7)`` float64, columns ``SHOT_COLUMNS``, in firing order.
    - ``progress``: per-shot arrays ``shot``, ``iou``, ``predicted_iou``,
      ``removed_volume_mm3``, ``predicted_removed_volume_mm3`` (NaN where not measured).
    """

    metrics: Dict[str, Any]
    grid: Grid
    surfaces: Dict[str, Optional[np.ndarray]]
    shots: np.ndarray
    progress: Dict[str, np.ndarray]


#: The columns of a shots array (as in ``shots.csv``).
SHOT_COLUMNS = ("x_mm", "y_mm", "z_mm", "tilt_x_rad", "tilt_y_rad", "duty_pct", "energy_j")


def _overrides(overrides: Optional[Mapping[str, Any]], kw: Mapping[str, Any]) -> Dict[str, Any]:
    out: Dict[str, Any] = dict(overrides or {})
    for k, v in kw.items():
        out[k.replace("__", ".")] = v
    return out


def load_scenario(
    name_or_path: Union[str, "os.PathLike[str]"],
    overrides: Optional[Mapping[str, Any]] = None,
    /,
    **kw: Any,
) -> Scenario:
    """Loads a scenario: a TOML file if ``name_or_path`` is a path that exists, else a
    built-in by name (``builtin_scenarios()``), with dotted-field overrides applied before
    validation.

    Overrides come as a mapping (``{"planner.nodes": 4000}``), as keywords with ``__`` for
    the dot (``planner__nodes=4000``), or both; a keyword wins.

    Raises ``ScenarioError`` (a ``ValueError``) naming the source, the field and the value
    when the scenario or an override is refused; ``.field`` and ``.value`` carry them.
    """
    return _rats.load_scenario(os.fspath(name_or_path), _overrides(overrides, kw))


def _scenario(s: ScenarioLike) -> Union[Scenario, str]:
    return s if isinstance(s, Scenario) else os.fspath(s)


def run(
    scenario: ScenarioLike = "square_well",
    seed: int = 1,
    mode: Optional[str] = None,
    ideal: bool = False,
    backend: str = "auto",
) -> RunResult:
    """Runs one closed-loop resection against the simulated plant, exactly as
    ``rats run SCENARIO --seed SEED [--mode MODE] [--ideal] --backend BACKEND`` does: the
    same metrics for the same scenario and seed.

    ``mode`` is ``"feedforward"``, ``"feedback"`` or None (the scenario's ``run.mode``);
    ``ideal`` turns the plant's deviations off; ``backend`` is ``"auto"`` (a hardware GPU
    if there is one, else the CPU), ``"cpu"`` or ``"gpu"``. The GIL is released while it
    runs.
    """
    d = _rats.run(_scenario(scenario), seed=seed, mode=mode, ideal=ideal, backend=backend)
    return RunResult(
        metrics=d["metrics"],
        grid=Grid._of(d["grid"]),
        surfaces=d["surfaces"],
        shots=d["shots"],
        progress=d["progress"],
    )


def plan(
    scenario: ScenarioLike = "square_well",
    seed: int = 1,
    backend: str = "auto",
    nodes: Optional[int] = None,
) -> Dict[str, Any]:
    """Plans one tree from the initial surface, as ``rats plan --json`` does: the tree's
    statistics, ``predicted`` (the metrics the model predicts after its shots), ``shots``
    (``(N, 7)``, ``SHOT_COLUMNS``), ``grid`` and ``predicted_surface`` (``(ny, nx)`` mm).
    ``nodes`` overrides ``planner.nodes`` for this tree."""
    d = _rats.plan(_scenario(scenario), seed=seed, backend=backend, nodes=nodes)
    d["grid"] = Grid._of(d["grid"])
    return d


def fit(
    points: "np.typing.ArrayLike",
    energy_j: float,
    phi_j: Optional[float] = None,
    p: Optional[float] = None,
) -> Dict[str, Any]:
    """Fits one crater's point cloud (``(N, 3)`` x, y, z in mm, z up, the uncut surface
    near z = base) shot with ``energy_j``, as ``rats fit`` does: ``free`` (super-Gaussian,
    P free), ``fixed`` (P fixed at ``p``, else at the free fit's P) and ``gaussian``
    (P = 1), each with ``a_mm_per_j``, ``sigma_mm``, ``p``, ``center_mm``, ``base_mm``,
    ``rmse_mm`` and ``points``. ``phi_j`` is the ablation threshold (Table II's 1.939 J by
    default)."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    return _rats.fit(pts, energy_j, phi_j=phi_j, p=p)


def synth_crater(
    energy_j: float,
    a_mm_per_j: float = 0.334,
    sigma_mm: float = 0.473,
    p: float = 12.73,
    phi_j: Optional[float] = None,
    center_mm: Tuple[float, float] = (0.0, 0.0),
    half_mm: float = 1.2,
    pitch_mm: float = 0.02,
    noise_mm: float = 0.02,
    seed: int = 1,
) -> np.ndarray:
    """A synthetic crater point cloud from the model (``rats fit --synthesize``): an
    ``(N, 3)`` array on a lateral grid of ``pitch_mm`` within ``±half_mm`` of
    ``center_mm``, with seeded normal noise of ``noise_mm`` on z."""
    return _rats.synth_crater(
        energy_j,
        a_mm_per_j=a_mm_per_j,
        sigma_mm=sigma_mm,
        p=p,
        phi_j=phi_j,
        center_mm=tuple(center_mm),
        half_mm=half_mm,
        pitch_mm=pitch_mm,
        noise_mm=noise_mm,
        seed=seed,
    )


def simulate_camera(
    tilt_deg: float = 10.0,
    lesion_mm: Tuple[float, float] = (12.0, 9.0),
    distance_mm: float = 300.0,
    seed: int = 1,
) -> Dict[str, Any]:
    """The simulated RealSense D435i (colour-aligned, 1280 × 720) ``distance_mm`` above
    tissue tilted by ``tilt_deg`` about x, with an elliptic tinted lesion of full axes
    ``lesion_mm``, as ``rats roi --simulate`` renders it: ``depth_mm`` ``(h, w)`` float32
    (0 = no depth), ``color`` ``(h, w, 3)`` uint8, ``intrinsics`` (``rs2_intrinsics``'
    fields and ``depth_scale``) and ``base_from_camera`` (4 × 4, mm; the base frame is the
    tissue's here)."""
    d = _rats.simulate_camera(tilt_deg=tilt_deg, lesion_mm=tuple(lesion_mm), distance_mm=distance_mm, seed=seed)
    d["intrinsics"] = json.loads(d["intrinsics"])
    return d


def roi(
    depth_mm: np.ndarray,
    color: np.ndarray,
    intrinsics: Mapping[str, Any],
    base_from_camera: Optional[np.ndarray] = None,
    polygon: Optional[Sequence[Tuple[float, float]]] = None,
    field_mm: float = 7.168,
    overlap_mm: float = 1.0,
) -> Dict[str, Any]:
    """The region of interest of an aligned RGB-D frame and the OCT fields that cover it,
    as ``rats roi`` finds them: the tinted lesion (or ``polygon`` in pixels ``(u, v)``),
    the fitted tissue ``plane``, ``outline_mm`` ``(N, 3)`` and ``fields`` (centre and
    in-plane axes), all in the frame ``base_from_camera`` maps to (default: the camera's).
    ``intrinsics`` holds ``rs2_intrinsics``' fields (as a pyrealsense2 user dumps them)."""
    r = _rats.roi(
        np.ascontiguousarray(depth_mm, dtype=np.float32),
        np.ascontiguousarray(color, dtype=np.uint8),
        json.dumps(dict(intrinsics)),
        base_from_camera=None if base_from_camera is None else np.ascontiguousarray(base_from_camera, dtype=np.float64),
        polygon=None if polygon is None else [(float(u), float(v)) for u, v in polygon],
        field_mm=field_mm,
        overlap_mm=overlap_mm,
    )
    r["outline_mm"] = np.asarray(r["outline_mm"], dtype=np.float64).reshape(-1, 3)
    return r


def sweep_runs(path: Union[str, "os.PathLike[str]"]) -> list:
    """Every run of a sweep file in the sweep's fixed order: dicts of ``index``,
    ``config``, ``seed``, ``mode`` and ``fields`` (the swept fields' values). Validates
    every configuration first, as ``rats sweep`` does."""
    return _rats.sweep_runs(os.fspath(path))


def sweep(
    path: Union[str, "os.PathLike[str]"],
    out: Union[str, "os.PathLike[str]"],
    *,
    jobs: int = 2,
    shard: Optional[Tuple[int, int]] = None,
    runs: Optional[Sequence[int]] = None,
    backend: str = "auto",
    summarize: bool = True,
) -> Dict[str, Any]:
    """Runs a sweep file into the folder ``out``, as ``rats sweep PATH --out OUT`` does:
    all of it, shard ``(i, n)`` (the runs with ``index % n == i``, as ``--shard i/n``)
    and/or only the run indices ``runs``; finished runs are skipped, so many callers may
    share one folder. ``jobs`` threads run at once.

    Returns ``runs_total``, ``selected``, ``ran`` and ``skipped``; with ``summarize`` also
    what ``summarize_sweep`` returns.
    """
    return _rats.sweep(
        os.fspath(path),
        os.fspath(out),
        jobs=jobs,
        shard=None if shard is None else tuple(shard),
        runs=None if runs is None else [int(k) for k in runs],
        backend=backend,
        summarize=summarize,
    )


def summarize_sweep(out: Union[str, "os.PathLike[str]"], plot: bool = True) -> Dict[str, Any]:
    """Summarises a sweep folder as ``rats sweep summarize OUT`` does (``results.csv``,
    ``summary.csv``, ``summary_plot.json`` and, with ``plot``, ``summary.png``).

    Returns ``summary`` (one dict per configuration: the swept fields, ``mode``, ``runs``
    and ``<metric>_mean`` / ``_sd``), ``plot`` (what ``summary.png`` shows: panels, series,
    labels), ``summary_png`` (its path, or None) and ``plot_error`` (why it was not drawn,
    e.g. no font, or None).
    """
    return _rats.summarize_sweep(os.fspath(out), plot=plot)


def _restore_scenario(text: str, source: str, base_dir: str, overrides: str) -> Scenario:
    """Unpickles a ``Scenario`` (see ``Scenario.__reduce__``)."""
    return _rats._scenario_from_parts(text, source, base_dir, overrides)
