"""Numba kernels of voxlung, installed as ``voxlung.kernels``.

Kernels take raw arrays and scalars and write into ``out=`` arrays; they know no
voxlung object. Each kernel has a readable NumPy reference twin next to it
(``*_ref``), and ``tests/`` checks that they agree.
"""
