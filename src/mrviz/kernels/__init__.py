"""Pure numpy/numba kernels; they import nothing else from mrviz."""

from mrviz.kernels.compile_notice import listen as _listen

_listen()  # the CLI's "compiling kernels" notice, in every process that runs kernels
