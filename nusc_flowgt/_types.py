"""Array type aliases used in every signature."""
from typing import Any

import numpy as np
import numpy.typing as npt

NDArrayF32 = npt.NDArray[np.float32]
NDArrayF64 = npt.NDArray[np.float64]
NDArrayFloat = npt.NDArray[np.floating[Any]]
NDArrayInt = npt.NDArray[np.integer[Any]]
NDArrayI32 = npt.NDArray[np.int32]
NDArrayI64 = npt.NDArray[np.int64]
NDArrayBool = npt.NDArray[np.bool_]
NDArrayU8 = npt.NDArray[np.uint8]
NDArrayStr = npt.NDArray[np.str_]
# an array whose dtype is decided at run time (a column read from a table or a store)
NDArrayAny = npt.NDArray[Any]
