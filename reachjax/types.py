"""Type aliases of the public signatures (annotations only: nothing here is checked at run time)."""

from __future__ import annotations

import os
from typing import Any

from jax import Array
from jax.typing import ArrayLike, DTypeLike

#: Any pytree of arrays: network parameters, optimiser states, a value function's ``params``.
PyTree = Any
#: A file-system path.
PathLike = str | os.PathLike

__all__ = ["Array", "ArrayLike", "DTypeLike", "PathLike", "PyTree"]
