"""Map/reduce jobs: each module builds Steps from kernels; no engine imports."""
