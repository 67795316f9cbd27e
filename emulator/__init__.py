"""Emulation models with no I/O: AmigoBot firmware and Wi-Fi link."""

import fleet  # noqa: F401  (first: one BLAS thread per process, see fleet/__init__.py)
