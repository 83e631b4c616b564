# SPDX-License-Identifier: Apache-2.0
###########################################################################
# Small Warp functions shared by the kernel families
###########################################################################

from typing import Any

import warp as wp

# The dtypes the kernels read and write (T) and what they sum in (A): half types are summed in float32.
DATA_ACCUMULATOR_TYPES = (
    (wp.float16, wp.float32), (wp.bfloat16, wp.float32), (wp.float32, wp.float32), (wp.float64, wp.float64)
)


@wp.func
def takes_max(x: Any, best: Any) -> bool:
    """x replaces the running max: larger, or the first NaN (NaN propagates, as torch.amax)."""
    return x > best or (x != x and best == best)
