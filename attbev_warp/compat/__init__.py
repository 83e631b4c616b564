"""Drop-in twins of ops that detectors already call: ``mmcv`` (mmcv.ops), ``bevfusion`` (mmdet3d projects/BEVFusion)."""
