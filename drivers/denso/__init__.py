"""Denso RC8 adapter over b-CAP (our own client; DENSO's Python client is not on PyPI)."""
