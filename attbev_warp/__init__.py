"""attbev-warp: the AttBEV / BEVFusion LiDAR+camera detector with NVIDIA Warp kernels for its hot paths.

Layers, data flowing one way: ``kernels`` (Warp code) -> ``ops`` (torch custom ops)
-> ``compat`` (drop-in twins of mmcv / mmdet3d ops), ``nn`` (modules) -> ``cli``.
"""

__version__ = "0.1.0"
