"""Type stubs of the extension module ``rats._rats`` (Rust, PyO3). Use the wrappers in
``rats`` (they add keyword overrides and result types); these are what they call."""

from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

class RatsError(RuntimeError):
    """An error the engine reported: a file it cannot read or write, a GPU that failed."""

class ScenarioError(ValueError):
    """A scenario or sweep the engine refuses; the message names the source, the field
    and the value."""

    source: Optional[str]
    """The file or built-in, with its overrides."""
    field: Optional[str]
    """The dotted field to blame, if one is."""
    value: Optional[str]
    """The refused value (TOML notation), if one is to blame."""

class Scenario:
    """A validated scenario: a file or built-in with overrides applied. Picklable (it is
    rebuilt and validated again when unpickled)."""

    @property
    def name(self) -> str: ...
    @property
    def source(self) -> str: ...
    @property
    def overrides(self) -> Dict[str, Any]: ...
    def to_dict(self) -> Dict[str, Any]:
        """Every field, defaults filled in, as nested dicts."""
    def get(self, field: str) -> Any:
        """One dotted field's value; ``KeyError`` if there is none."""
    def with_overrides(self, overrides: Dict[str, Any]) -> "Scenario":
        """The same source with more overrides (later ones win)."""

def load_scenario(name_or_path: str, overrides: Optional[Dict[str, Any]] = None) -> Scenario: ...
def _scenario_from_parts(text: str, source: str, base_dir: str, overrides: str) -> Scenario: ...
def builtin_scenarios() -> List[str]: ...
def run(
    scenario: Union[Scenario, str],
    seed: int = 1,
    mode: Optional[str] = None,
    ideal: bool = False,
    backend: str = "auto",
) -> Dict[str, Any]:
    """``metrics`` (dict), ``grid`` (dict), ``surfaces`` (name → ``(ny, nx)`` float32 or
    None), ``shots`` (``(N, 7)`` float64), ``progress`` (name → 1-D array)."""
def plan(
    scenario: Union[Scenario, str],
    seed: int = 1,
    backend: str = "auto",
    nodes: Optional[int] = None,
) -> Dict[str, Any]: ...
def fit(
    points: npt.NDArray[np.float64],
    energy_j: float,
    phi_j: Optional[float] = None,
    p: Optional[float] = None,
) -> Dict[str, Any]: ...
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
) -> npt.NDArray[np.float64]: ...
def simulate_camera(
    tilt_deg: float = 10.0,
    lesion_mm: Tuple[float, float] = (12.0, 9.0),
    distance_mm: float = 300.0,
    seed: int = 1,
) -> Dict[str, Any]: ...
def roi(
    depth_mm: npt.NDArray[np.float32],
    color: npt.NDArray[np.uint8],
    intrinsics: str,
    base_from_camera: Optional[npt.NDArray[np.float64]] = None,
    polygon: Optional[List[Tuple[float, float]]] = None,
    field_mm: float = 7.168,
    overlap_mm: float = 1.0,
) -> Dict[str, Any]: ...
def sweep_runs(path: str) -> List[Dict[str, Any]]: ...
def sweep(
    path: str,
    out: str,
    *,
    jobs: int = 2,
    shard: Optional[Tuple[int, int]] = None,
    runs: Optional[List[int]] = None,
    backend: str = "auto",
    summarize: bool = True,
) -> Dict[str, Any]: ...
def summarize_sweep(out: str, plot: bool = True) -> Dict[str, Any]: ...
