"""nuScenes evaluation: results conversion and DetectionEval."""

from attbev_warp.eval.nuscenes import evaluate, format_report, to_nuscenes_results

__all__ = ["evaluate", "format_report", "to_nuscenes_results"]
