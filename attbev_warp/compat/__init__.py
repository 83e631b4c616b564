"""Drop-in twins of ops that detectors already call: ``mmcv`` (mmcv.ops), ``bevfusion`` (mmdet3d
projects/BEVFusion), ``bevdet`` (BEVDet's bev_pool_v2)."""
