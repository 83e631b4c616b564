"""Benchmarks (installed as ``attbev_warp.bench``): each op family adds a module with ``cases(device)``.

Run them all with ``attbev bench ops [--device cuda]``; the whole detector with ``attbev bench model``, training
with ``attbev bench train``. Results are kept in bench/RESULTS.md.
"""

from attbev_warp.bench import camera, cbam, sparse, voxel

FAMILIES = {
    "voxel": voxel.cases,
    "camera": camera.cases,
    "cbam": cbam.cases,
    "sparse": sparse.cases,
}
