from pathlib import Path

import pytest
import torch
from torch.nn import functional as F

from attbev_warp import ops
from attbev_warp.nn import SECOND, SECONDFPN, ConvFuser, DepthLSSTransform, GeneralizedLSSFPN, SwinTransformer
from attbev_warp.nn import TransFusionHead
from attbev_warp.nn.head import TransformerDecoderLayer
from attbev_warp.nn.swin import ShiftWindowMSA
from attbev_warp.testing import real_frame_points, real_rig

EXPECTED = Path(__file__).parent / "data" / "expected_keys.tsv"  # the public mmdet3d BEVFusion checkpoint's keys


def expected(prefix: str = "") -> dict[str, tuple[int, ...]]:
    """Keys and shapes of the public checkpoint under ``prefix`` (prefix stripped), or all of them."""
    keys = {}
    for line in EXPECTED.read_text().splitlines():
        name, shape = line.split("\t")
        head = prefix + "." if prefix else ""
        if name.startswith(head):
            keys[name[len(head):]] = tuple(int(s) for s in shape.strip("[]").split(",") if s.strip())
    return keys


@pytest.mark.parametrize("prefix, module", [
    ("pts_backbone", SECOND), ("pts_neck", SECONDFPN), ("fusion_layer", ConvFuser), ("img_neck", GeneralizedLSSFPN),
    ("view_transform", DepthLSSTransform), ("img_backbone", SwinTransformer), ("bbox_head", TransFusionHead),
])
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


def test_fpn_shapes():
    neck = GeneralizedLSSFPN((6, 8, 10), 4)
    outs = neck([torch.randn(2, 6, 8, 22), torch.randn(2, 8, 4, 11), torch.randn(2, 10, 2, 6)])
    assert [tuple(o.shape) for o in outs] == [(2, 4, 8, 22), (2, 4, 4, 11)]


def test_depth_lss_transform_on_real_rig():
    """The view transform on the bundled frame's calibration: shape, a plan reused per calibration,
    and the pooled BEV equal to the lifted-frustum reference."""
    torch.manual_seed(0)
    kw = dict(in_channels=16, out_channels=8, image_size=(64, 176), feature_size=(8, 22), dbound=(1.0, 60.0, 4.0))
    vt = DepthLSSTransform(**kw).eval()
    rig = real_rig()
    small_aug = rig["img_aug"].clone()
    small_aug[..., :2, :] *= 0.25  # the same crop at a quarter of the resolution
    feats = torch.randn(1, 6, 16, 8, 22)
    args = ([real_frame_points()], rig["lidar2image"], rig["camera_intrinsics"], rig["cam2lidar"], small_aug, rig["lidar_aug"])
    with torch.no_grad():
        out = vt(feats, *args)
        plan = vt._plan[1]
        assert vt(feats, *args).shape == out.shape == (1, 8, 180, 180) and vt._plan[1] is plan
        depth_image = ops.points_to_depth(args[0], args[1], small_aug, args[5], (64, 176))
        assert (depth_image > 0).any()
        d = vt.dtransform(depth_image.view(6, 1, 64, 176))
        x = vt.depthnet(torch.cat([d, feats.view(6, 16, 8, 22)], 1))
        depth, context = x[:, :15].softmax(1).view(1, 6, 15, 8, 22), x[:, 15:23].view(1, 6, 8, 8, 22)
        geometry = ops.frustum_geometry(rig["cam2lidar"], rig["camera_intrinsics"], small_aug, rig["lidar_aug"],
                                        (64, 176), (8, 22), (1.0, 60.0, 4.0))
        want = vt.downsample(ops.bev_pool_reference(depth, context, geometry))
    torch.testing.assert_close(out, want, rtol=1e-4, atol=1e-5)
    assert torch.equal(vt.frustum[..., 2][:, 0, 0], torch.arange(1.0, 60.0, 4.0))


def test_swin_shapes_on_bevfusion_input():
    swin = SwinTransformer().eval()
    with torch.no_grad():
        outs = swin(torch.randn(1, 3, 256, 704))
    assert [tuple(o.shape) for o in outs] == [(1, 192, 32, 88), (1, 384, 16, 44), (1, 768, 8, 22)]


def test_swin_relative_position_index_is_the_original_swin_index():
    """mmdet builds it with double_step_seq + flip; the original Swin builds it from coordinate differences."""
    window = 7
    coords = torch.stack(torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")).flatten(1)
    rel = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0) + (window - 1)
    original = rel[..., 0] * (2 * window - 1) + rel[..., 1]
    swin = SwinTransformer(depths=(2,), num_heads=(3,), out_indices=(0,))
    assert torch.equal(swin.stages[0].blocks[0].attn.w_msa.relative_position_index, original)


def test_swin_shift_mask_regions():
    attn = ShiftWindowMSA(dims=6, heads=3, window=7, shift=3)
    mask = attn.attention_mask(14, 14, "cpu")
    assert mask.shape == (4, 49, 49) and set(mask.unique().tolist()) == {0.0, -100.0}
    assert (mask[0] == 0).all()  # the top-left window lies inside one region of the rolled map
    assert (mask[3] != 0).any()  # the bottom-right window straddles the wrapped regions
    assert ShiftWindowMSA(6, 3, 7, 0).attention_mask(14, 14, "cpu") is None


def test_window_attention_is_mmdets_formula():
    """WindowMSA = mmdet's explicit softmax(q k^T * scale + bias + mask) v,
    with and without the shift mask, in float64."""
    torch.manual_seed(0)
    attn = ShiftWindowMSA(dims=12, heads=3, window=7, shift=3).double()
    msa = attn.w_msa
    torch.nn.init.normal_(msa.relative_position_bias_table)
    mask = attn.attention_mask(14, 14, "cpu").double()
    x = torch.randn(2 * mask.shape[0], 49, 12, dtype=torch.float64)
    for m in (None, mask):
        b, n, c = x.shape
        q, k, v = msa.qkv(x).reshape(b, n, 3, 3, c // 3).permute(2, 0, 3, 1, 4)
        logits = (q * msa.scale) @ k.transpose(-2, -1)
        bias = msa.relative_position_bias_table[msa.relative_position_index.view(-1)].view(n, n, -1)
        logits = logits + bias.permute(2, 0, 1)[None]
        if m is not None:
            logits = (logits.view(b // m.shape[0], m.shape[0], 3, n, n) + m[None, :, None]).view(-1, 3, n, n)
        want = msa.proj((logits.softmax(-1) @ v).transpose(1, 2).reshape(b, n, c))
        torch.testing.assert_close(msa(x, m), want)


def test_swin_pads_odd_sizes():
    swin = SwinTransformer(depths=(2, 2), num_heads=(3, 6), out_indices=(0, 1)).eval()
    with torch.no_grad():
        outs = swin(torch.randn(2, 3, 50, 90))  # 13 x 23 tokens: padded to windows of 7, merged with corner padding
    assert [tuple(o.shape) for o in outs] == [(2, 96, 13, 23), (2, 192, 7, 12)]


def test_transfusion_head_forward_and_decode():
    torch.manual_seed(0)
    head = TransFusionHead(in_channels=16, hidden_channel=32, num_proposals=20, head_conv=8).eval()
    with torch.no_grad():
        preds = head(torch.randn(2, 16, 12, 14))
        dets = head.decode(preds)
    assert preds["center"].shape == (2, 2, 20) and preds["heatmap"].shape == (2, 10, 20)
    assert preds["dense_heatmap"].shape == (2, 10, 12, 14) and preds["query_labels"].shape == (2, 20)
    assert len(dets) == 2 and dets[0].boxes.shape[1] == 9 and (dets[0].scores >= 0).all()


def test_heatmap_peaks():
    head = TransFusionHead(in_channels=4, hidden_channel=8, num_proposals=4)
    h = torch.zeros(1, 10, 5, 5)
    h[0, 0, 2, 2], h[0, 0, 2, 3] = 0.9, 0.5  # a peak and a non-peak
    h[0, 1, 0, 0] = 0.8  # on the border: zeroed for classes 0-7
    h[0, 8, 0, 0], h[0, 8, 0, 1] = 0.7, 0.6  # pedestrian: kernel 1, every cell kept
    p = head.peaks(h)
    assert p[0, 0, 2, 2] == 0.9 and p[0, 0, 2, 3] == 0 and p[0, 1, 0, 0] == 0
    assert p[0, 8, 0, 0] == 0.7 and p[0, 8, 0, 1] == 0.6


def test_decode_boxes():
    head = TransFusionHead(in_channels=4, hidden_channel=8, num_proposals=2)
    preds = {
        "center": torch.tensor([[[90.0, 300.0], [90.0, 90.0]]]),  # [B, (x, y), Q] in grid units
        "height": torch.tensor([[[1.0, 0.0]]]),
        "dim": torch.log(torch.tensor([[[4.0, 1.0], [2.0, 1.0], [2.0, 1.0]]])),
        "rot": torch.tensor([[[1.0, 0.0], [0.0, 1.0]]]),
        "vel": torch.tensor([[[0.5, 0.0], [0.0, 0.0]]]),
        "heatmap": torch.tensor([[[10.0, 10.0]] + [[-10.0, -10.0]] * 9]),
        "query_heatmap_score": torch.full((1, 10, 2), 0.5),
        "query_labels": torch.tensor([[0, 0]]),
    }
    (det,) = head.decode(preds)
    # query 1 has x = 300 * 0.6 - 54 = 126 m: outside post_center_range, dropped.
    assert det.boxes.shape == (1, 9)
    x, y, z, dx, dy, dz, yaw, vx, vy = det.boxes[0].tolist()
    assert (x, y, z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-5) and (dx, dy, dz) == pytest.approx((4, 2, 2))
    assert yaw == pytest.approx(torch.pi / 2) and (vx, vy) == (0.5, 0.0)
    assert det.scores[0] == pytest.approx(torch.sigmoid(torch.tensor(10.0)).item() * 0.5) and det.labels[0] == 0


def test_decoder_layer_is_the_spec_formula():
    """Spec §6.6 written out with explicit softmax attention (2 heads, random projections): self-attention takes
    q + qpe as query, key and value; cross-attention's value is key + kpe; post-norm residuals; the FFN."""
    torch.manual_seed(0)
    c, heads = 8, 2
    layer = TransformerDecoderLayer(c, heads=heads, hidden=16, dropout=0.1).eval()
    query, key = torch.randn(2, 3, c), torch.randn(2, 5, c)
    query_pos, key_pos = torch.rand(2, 3, 2) * 10, torch.rand(2, 5, 2) * 10

    def mha(attn, q, k, v):
        wq, wk, wv = attn.in_proj_weight.chunk(3)
        bq, bk, bv = attn.in_proj_bias.chunk(3)
        split = lambda t: t.view(t.shape[0], t.shape[1], heads, c // heads).transpose(1, 2)  # noqa: E731
        q, k, v = split(q @ wq.T + bq), split(k @ wk.T + bk), split(v @ wv.T + bv)
        weights = torch.softmax(q @ k.transpose(-1, -2) * (c // heads) ** -0.5, -1)
        out = (weights @ v).transpose(1, 2).reshape(q.shape[0], -1, c)
        return out @ attn.out_proj.weight.T + attn.out_proj.bias

    with torch.no_grad():
        got = layer(query, key, query_pos, key_pos)
        qpe, kpe = layer.self_posembed(query_pos), layer.cross_posembed(key_pos)
        assert qpe.abs().mean() > 1e-2 and kpe.abs().mean() > 1e-2  # the positions take part
        norm = [lambda t, n=n: F.layer_norm(t, (c,), n.weight, n.bias, n.eps) for n in layer.norms]
        q = query + qpe
        q1 = norm[0](query + mha(layer.self_attn.attn, q, q, q))
        k = key + kpe
        q2 = norm[1](q1 + mha(layer.cross_attn.attn, q1 + qpe, k, k))
        up, down = layer.ffn.layers[0][0], layer.ffn.layers[1]
        want = norm[2](q2 + down(torch.relu(up(q2))))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
