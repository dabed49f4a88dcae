"""The identification's compiled kernels (``shared.jit``): importing this package compiles
them, or loads them from their cache, all at once.

``memory``  the long-memory layer's band statistics, its law's force and its envelope solve;
``window``  the window's statistics, its solve for every order and the polynomials' ranges.
"""

from shared.nima.kernels import memory, window  # noqa: F401
