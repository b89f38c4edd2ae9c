"""The numerical core: level sets -> narrow band -> Killing system -> solve -> field -> integrator.

Imports only numpy, scipy, numba and itself; optional accelerators (CuPy,
dask) are imported where they are used.
"""
