"""Warp kernels of attbev-warp, grouped by what the data is (installed as ``attbev_warp.kernels``).

Warp code only: no torch import anywhere under this package. One Python module per
kernel family, so each family is compiled once and cached by Warp.
"""
