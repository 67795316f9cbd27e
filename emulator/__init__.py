"""Emulation models with no I/O: AmigoBot firmware and Wi-Fi link."""
