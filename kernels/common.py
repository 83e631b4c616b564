# SPDX-License-Identifier: Apache-2.0
###########################################################################
# Small Warp functions shared by the kernel families
###########################################################################

from typing import Any

import warp as wp


@wp.func
def takes_max(x: Any, best: Any) -> bool:
    """x replaces the running max: larger, or the first NaN (NaN propagates, as torch.amax)."""
    return x > best or (x != x and best == best)
