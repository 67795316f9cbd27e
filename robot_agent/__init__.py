"""The robot agent: firmware emulation wired to Zenoh."""

import fleet  # noqa: F401  (first: one BLAS thread per process, see fleet/__init__.py)
