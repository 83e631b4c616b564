"""Benchmarks (installed as ``attbev_warp.bench``): each op family adds a module with ``cases(device)``.

Run them all with ``attbev bench ops [--device cuda]``; results are kept in bench/RESULTS.md.
"""

from attbev_warp.bench import camera, cbam, model, sparse, voxel

FAMILIES = {
    "voxel": voxel.cases,
    "camera": camera.cases,
    "cbam": cbam.cases,
    "sparse": sparse.cases,
    "model": model.cases,
}
