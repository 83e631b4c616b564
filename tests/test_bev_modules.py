from pathlib import Path

import pytest
import torch

from attbev_warp.nn import SECOND, SECONDFPN, ConvFuser

EXPECTED = Path(__file__).parent / "data" / "expected_keys.tsv"  # the public mmdet3d BEVFusion checkpoint's keys


def expected(prefix: str) -> dict[str, tuple[int, ...]]:
    keys = {}
    for line in EXPECTED.read_text().splitlines():
        name, shape = line.split("\t")
        if name.startswith(prefix + "."):
            keys[name[len(prefix) + 1:]] = tuple(int(s) for s in shape.strip("[]").split(",") if s.strip())
    return keys


@pytest.mark.parametrize("prefix, module", [("pts_backbone", SECOND), ("pts_neck", SECONDFPN), ("fusion_layer", ConvFuser)])
def test_state_dict_matches_public_checkpoint(prefix, module):
    got = {k: tuple(v.shape) for k, v in module().state_dict().items()}
    assert got == expected(prefix)


def test_second_and_fpn_shapes_and_bn():
    backbone, neck = SECOND(in_channels=8, out_channels=(4, 6), layer_nums=(1, 2)), SECONDFPN((4, 6), (5, 5), (1, 2))
    outs = backbone(torch.randn(2, 8, 12, 10))
    assert [tuple(o.shape) for o in outs] == [(2, 4, 12, 10), (2, 6, 6, 5)]
    assert neck(outs).shape == (2, 10, 12, 10)
    bn = backbone.blocks[0][1]
    assert bn.eps == 1e-3 and bn.momentum == 0.01
    with pytest.raises(ValueError, match="one entry per stage"):
        SECOND(out_channels=(1, 2), layer_nums=(1,))
    with pytest.raises(ValueError, match="expected 2 feature maps"):
        neck(outs[:1])
