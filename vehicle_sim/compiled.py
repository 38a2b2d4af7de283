"""The simulator's two inner loops compiled by numba, for in-process campaigns.

:func:`enable` compiles :func:`vehicle_sim.dynamics.rk4_steps` (the RK4 steps) and
:func:`vehicle_sim.disturbances.gauss_markov` (the gust), or loads them from numba's cache
in ``__pycache__``, and has this process run them compiled from then on. The programs never
call it: ``vehicle-sim`` runs the same source interpreted and starts without numba's import
(about a second of CPU). nopython without fastmath: every operation is IEEE double in the
source's order and ``sin``/``cos`` are libm's, so the numbers are those of the interpreted
source (``tests/test_sim_dynamics.py`` compares the two bit for bit).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numba

from vehicle_sim import disturbances, dynamics

__all__ = ["enable", "kernels"]

_F2 = numba.types.UniTuple(numba.float64, 2)
_F8 = numba.types.UniTuple(numba.float64, 8)
_RK4 = _F8(_F8, _F2, _F2, numba.types.UniTuple(numba.float64, 6), numba.float64, numba.int64,
           numba.float64[:, ::1], numba.float64[::1])
_GUST = _F2(numba.float64[:, ::1], *[numba.float64] * 6, numba.float64[:, ::1])


@functools.cache
def kernels() -> tuple[Callable[..., tuple[float, ...]], Callable[..., tuple[float, float]]]:
    """The two loops compiled (or loaded from the cache): (rk4_steps, gauss_markov); made once per process."""
    return (numba.njit(_RK4, cache=True)(dynamics.rk4_steps),
            numba.njit(_GUST, cache=True)(disturbances.gauss_markov))


def enable() -> None:
    """Run both loops compiled in this process from now on."""
    rk4, gust = kernels()
    dynamics.use_compiled(rk4)
    disturbances.use_compiled(gust)
