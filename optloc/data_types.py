"""Type aliases of the public API, with the shapes they stand for.

Examples
--------
>>> from optloc.data_types import Seed
>>> import numpy as np
>>> isinstance(np.random.default_rng(0), Seed.__args__[1])
True
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["ArrayLike", "Positions", "AnchorSpec", "Seed", "NodeLabel", "Edges"]

#: Node positions, ``(n, 3)`` (NaN rows allowed where a position is unknown).
Positions = ArrayLike
#: An anchor set: a boolean mask of length ``n`` or anchor indices.
AnchorSpec = ArrayLike
#: Randomness: None (fresh entropy), an int seed or a ``numpy.random.Generator``.
Seed = int | np.random.Generator | None
#: A node label as a problem file writes it.
NodeLabel = int | str
#: Node pairs, ``(e, 2)`` integer indices.
Edges = ArrayLike
