"""Pure numpy/numba kernels; they import nothing else from mrviz."""
