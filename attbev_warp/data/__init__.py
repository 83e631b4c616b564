"""Data: the bundled real nuScenes frame (``sample``); nuScenes datasets come later."""
