"""Type stubs of the calcmesh package (see __init__.py for the docs)."""

import os
from collections.abc import Mapping
from typing import Any, Callable, Dict, Iterator, List, NamedTuple, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

PathLike = Union[str, os.PathLike[str]]
Progress = Union[Callable[[str, float], Any], bool, None]
ArrayLike = npt.ArrayLike

class Error(Exception):
    """Every error calcmesh raises."""

class InputError(Error):
    """An input file, array or mesh was refused (the message names it)."""

class ConfigError(Error):
    """The configuration was refused (the message names the key)."""

class MeshingError(Error):
    """A pipeline stage failed on valid inputs (the message names the stage)."""

class Image(NamedTuple):
    """A 3-D array and its 4 x 4 voxel -> RAS mm affine."""

    array: np.ndarray
    affine: np.ndarray

class Cells(NamedTuple):
    """One kind's cells: M x k node indices and M element ids."""

    nodes: npt.NDArray[np.int64]
    ids: npt.NDArray[np.int64]

class Surface(NamedTuple):
    """An element-face surface: element ids and 0-based faces (0 = Abaqus S1)."""

    element_ids: npt.NDArray[np.int64]
    faces: npt.NDArray[np.int64]

class Mesh:
    """A volume mesh with ids, sets and surfaces."""

    @property
    def num_nodes(self) -> int: ...
    @property
    def num_cells(self) -> int: ...
    @property
    def points(self) -> npt.NDArray[np.float64]: ...
    @property
    def node_ids(self) -> npt.NDArray[np.int64]: ...
    @property
    def cells(self) -> Dict[str, Cells]: ...
    @property
    def cell_sets(self) -> Dict[str, npt.NDArray[np.int64]]: ...
    @property
    def node_sets(self) -> Dict[str, npt.NDArray[np.int64]]: ...
    @property
    def surfaces(self) -> Dict[str, Surface]: ...
    @property
    def parts(self) -> Dict[str, npt.NDArray[np.int64]]: ...
    def write(self, path: PathLike) -> None: ...
    def to_meshio(self) -> Any: ...
    def to_pyvista(self) -> Any: ...

def read_mesh(path: PathLike) -> Mesh: ...

class Phantom(Mapping[str, Any]):
    """Keys exactly image, affine, heart; truths as attributes."""

    truth: Image
    truth_fine: Image
    def __getitem__(self, key: str) -> Any: ...
    def __iter__(self) -> Iterator[str]: ...
    def __len__(self) -> int: ...
    def write(self, folder: PathLike, preview: bool = False) -> List[str]: ...

def phantom(seed: int = 0, preset: str = "default", size: int = 128, spacing: float = 1.25) -> Phantom: ...

class Result:
    """The calcified mesh, the masks, the report."""

    @property
    def mesh(self) -> Mesh: ...
    @property
    def y0(self) -> Optional[Image]: ...
    @property
    def y_ca2(self) -> Optional[Image]: ...
    @property
    def report(self) -> Dict[str, Any]: ...
    @property
    def threads(self) -> int: ...
    @property
    def config_toml(self) -> str: ...
    def write(self, out: PathLike) -> List[str]: ...

def calcify(
    image: Optional[ArrayLike] = None,
    affine: Optional[ArrayLike] = None,
    heart: Union[Mesh, PathLike, None] = None,
    seg: Union[ArrayLike, Image, Tuple[ArrayLike, ArrayLike], None] = None,
    fine: bool = False,
    config: Optional[Mapping[str, Any]] = None,
    *,
    threads: Optional[int] = None,
    progress: Progress = None,
) -> Result: ...
def run(
    image: Optional[PathLike] = None,
    heart: Optional[PathLike] = None,
    out: Optional[PathLike] = None,
    seg: Optional[PathLike] = None,
    fine: bool = False,
    config: Optional[Mapping[str, Any]] = None,
    *,
    threads: Optional[int] = None,
    progress: Progress = None,
) -> Result: ...
