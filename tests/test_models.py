import math

import pytest
import torch

from attbev_warp.data import sample
from attbev_warp.models import BEVFusionConfig, build_model, load_bevfusion_checkpoint, preset_config

from conftest import requires_cuda
from test_bev_modules import expected


def test_full_presets_have_the_public_checkpoint_keys():
    want = expected()
    got = {k: tuple(v.shape) for k, v in build_model("bevfusion").state_dict().items()}
    assert got == want  # all 582 keys and shapes
    attbev = {k: tuple(v.shape) for k, v in build_model("attbev").state_dict().items()}
    assert set(attbev) - set(want) == {k for k in attbev if k.startswith("fusion_layer.attention.")}


def test_bevfusion_parameter_count():
    """40.80 M learnable parameters, as the checkpoint's key shapes add up to (the spec's table says ~39.8 M, but its
    view_transform row, 1.61 M, disagrees with its own key list, 2.61 M)."""
    buffers = ("running_mean", "running_var", "num_batches_tracked", "relative_position_index")
    want = sum(math.prod(shape) for key, shape in expected().items() if not key.endswith(buffers))
    count = sum(p.numel() for p in build_model("bevfusion").parameters())
    assert count == want and abs(count / 40.80e6 - 1) < 1e-3, (count, want)


@pytest.mark.parametrize("preset", ["bevfusion", "attbev"])
def test_full_presets_predict_on_cpu(preset):
    """Full size on the real frame (hard voxelization + ConvFuser; dynamic + CBAM): every stage's output has the
    public model's shape, the LiDAR BEV is active exactly around the occupied voxel columns (in [B, C, X, Y]
    order: the map transposed is not) and the 200 boxes are finite and inside the point-cloud range."""
    torch.manual_seed(0)
    model = build_model(preset).eval()
    seen = {}
    for name in ("view_transform", "pts_voxel_encoder", "pts_middle_encoder", "fusion_layer", "pts_neck"):
        getattr(model, name).register_forward_hook(lambda m, i, out, name=name: seen.__setitem__(name, out))
    (det,) = model.predict(sample.sample_batch(model.cfg.image_size))
    shapes = {k: tuple(v.shape) for k, v in seen.items() if k != "pts_voxel_encoder"}
    assert shapes == {"view_transform": (1, 80, 180, 180), "pts_middle_encoder": (1, 256, 180, 180),
                      "fusion_layer": (1, 256, 180, 180), "pts_neck": (1, 512, 180, 180)}
    assert (seen["view_transform"] != 0).any(1).float().mean() > 0.2  # the six cameras cover the BEV ring
    _, coords = seen["pts_voxel_encoder"]
    occupied = torch.zeros(1, 1, 180, 180)
    occupied[0, 0, coords[:, 1].long() // 8, coords[:, 2].long() // 8] = 1  # (b, x, y, z), 8x down to the BEV
    reach = torch.nn.functional.max_pool2d(occupied, 3, 1, 1)[0, 0] > 0  # a stride-2 layer reaches 1 cell further
    active = (seen["pts_middle_encoder"][0] != 0).any(0)
    assert not (active & ~reach).any() and (active & ~reach.T).sum() > 1000
    assert (active & (occupied[0, 0] > 0)).sum() > 0.9 * occupied.sum()
    assert det.boxes.shape == (model.cfg.num_proposals, 9) and torch.isfinite(det.boxes).all()
    assert (det.boxes[:, :2].abs() <= 54).all() and (det.boxes[:, 3:6] > 0).all()
    assert ((det.labels >= 0) & (det.labels < 10)).all() and ((det.scores >= 0) & (det.scores <= 1)).all()


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    model = build_model("attbev-tiny").eval()
    torch.save({"state_dict": model.state_dict()}, tmp_path / "ckpt.pth")
    torch.manual_seed(1)
    loaded = build_model("attbev-tiny").eval()
    report = load_bevfusion_checkpoint(loaded, str(tmp_path / "ckpt.pth"))
    assert not report.missing and not report.unexpected
    batch = sample.sample_batch(model.cfg.image_size)
    with torch.no_grad():
        want, got = model(batch), loaded(batch)
    assert all(torch.equal(want[k], got[k]) for k in want)


@pytest.mark.parametrize("preset", ["bevfusion-tiny", "attbev-tiny"])
def test_predict_on_the_bundled_frame(preset):
    torch.manual_seed(0)
    model = build_model(preset).eval()
    batch = sample.sample_batch(model.cfg.image_size)
    (det,) = model.predict(batch)
    assert det.boxes.shape[1] == 9 and 0 < det.boxes.shape[0] == det.scores.shape[0] == det.labels.shape[0] <= 50
    assert ((det.labels >= 0) & (det.labels < 10)).all() and (det.scores >= 0).all() and (det.scores <= 1).all()
    assert (det.boxes[:, 3:6] > 0).all()


def test_checkpoint_loading_and_reports():
    src = build_model("bevfusion-tiny")
    state = {f"module.{k}": v for k, v in src.state_dict().items()}
    key = "pts_middle_encoder.conv_input.0.weight"
    state[f"module.{key}"] = state[f"module.{key}"].permute(1, 2, 3, 4, 0)  # spconv 1 layout
    dst = build_model("attbev-tiny")
    report = load_bevfusion_checkpoint(dst, {"state_dict": state})
    assert report.converted == [key] and not report.unexpected
    assert report.missing and all(k.startswith("fusion_layer.attention.") for k in report.missing)
    assert torch.equal(dst.state_dict()[key], src.state_dict()[key])
    assert torch.equal(dst.fusion_layer[0].weight, src.fusion_layer[0].weight)
    del state["module.bbox_head.shared_conv.bias"]
    state["module.extra.weight"] = torch.zeros(1)
    with pytest.raises(KeyError, match="bbox_head.shared_conv.bias.*extra.weight"):
        load_bevfusion_checkpoint(build_model("bevfusion-tiny"), state)


def test_build_model_rejects_unknown():
    with pytest.raises(ValueError, match="preset must be one of"):
        build_model("pointpillars")
    with pytest.raises(ValueError, match="unknown config fields"):
        build_model("attbev-tiny", num_propsals=3)


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_config_round_trip_and_overrides(tmp_path, suffix):
    cfg = preset_config("attbev-tiny").override(["num_proposals=20", "cbam.reduction=8", "max_voxels=[100, 200]"])
    assert cfg.num_proposals == 20 and cfg.cbam == {"reduction": 8} and list(cfg.max_voxels) == [100, 200]
    path = tmp_path / f"cfg{suffix}"
    cfg.dump(path)
    assert BEVFusionConfig.load(path).to_dict() == cfg.to_dict()
    assert build_model(BEVFusionConfig.load(path)).fusion_layer.attention.reduction == 8
    with pytest.raises(ValueError, match="unknown config field 'num_propsals'"):
        cfg.override(["num_propsals=3"])
    with pytest.raises(ValueError, match="must look like field=value"):
        cfg.override(["num_proposals"])
    with pytest.raises(ValueError, match="is not a mapping field"):
        cfg.override(["num_proposals.x=1"])


def test_cli_print_config(capsys):
    from attbev_warp import cli

    assert cli.main(["print-config", "--preset", "bevfusion", "--set", "num_proposals=100"]) == 0
    out = capsys.readouterr().out
    assert "num_proposals: 100" in out and "voxelization: hard" in out


def test_mit_checkpoint_names_load():
    from attbev_warp.models.checkpoint import MIT_DECODER, MIT_PREFIXES

    src = build_model("bevfusion-tiny")
    mit = {}
    for name, value in src.state_dict().items():  # rename our keys to the MIT scheme, the inverse of the map
        for old, new in MIT_PREFIXES:
            if name.startswith(new):
                name = old + name[len(new):]
                break
        for a, b in MIT_DECODER:
            name = name.replace(b, a) if ".decoder." in name else name
        mit[name] = value
    assert "heads.object.decoder.0.multihead_attn.in_proj_weight" in mit and "encoders.lidar.backbone.conv_input.0.weight" in mit
    # Written out, not derived from the tables: a typo in MIT_PREFIXES / MIT_DECODER shows here.
    from attbev_warp.models.checkpoint import mit_to_mmdet3d
    for mit_name, ours in (
        ("heads.object.decoder.0.linear1.weight", "bbox_head.decoder.0.ffn.layers.0.0.weight"),
        ("heads.object.decoder.0.linear2.bias", "bbox_head.decoder.0.ffn.layers.1.bias"),
        ("heads.object.decoder.0.self_attn.in_proj_weight", "bbox_head.decoder.0.self_attn.attn.in_proj_weight"),
        ("heads.object.decoder.0.multihead_attn.out_proj.bias", "bbox_head.decoder.0.cross_attn.attn.out_proj.bias"),
        ("heads.object.decoder.0.norm3.bias", "bbox_head.decoder.0.norms.2.bias"),
        ("encoders.camera.vtransform.dtransform.0.weight", "view_transform.dtransform.0.weight"),
        ("encoders.camera.backbone.patch_embed.projection.weight", "img_backbone.patch_embed.projection.weight"),
        ("decoder.neck.deblocks.0.0.weight", "pts_neck.deblocks.0.0.weight"),
        ("fuser.0.weight", "fusion_layer.0.weight"),
    ):
        assert mit_to_mmdet3d(mit_name) == ours and ours in src.state_dict(), (mit_name, ours)
    dst = build_model("bevfusion-tiny")
    report = load_bevfusion_checkpoint(dst, mit)
    assert not report.missing and not report.unexpected
    for k, v in src.state_dict().items():
        assert torch.equal(dst.state_dict()[k], v), k


@requires_cuda
@pytest.mark.parametrize("preset", ["bevfusion-tiny", "attbev-tiny"])
def test_cuda_forward_matches_cpu(preset):
    """The whole detector (Warp ops on both devices) gives the same BEV features and dense heatmap on CUDA as
    on CPU (the per-query outputs follow a top-k that float noise may reorder, so they are not compared)."""
    torch.manual_seed(0)
    model = build_model(preset).eval()
    with torch.no_grad():
        want = model.extract_feat(sample.sample_batch(model.cfg.image_size))
        want_heat = model.bbox_head(want)["dense_heatmap"]
        model.cuda()
        got = model.extract_feat(sample.sample_batch(model.cfg.image_size, device="cuda"))
        got_heat = model.bbox_head(got)["dense_heatmap"]
    torch.testing.assert_close(got.cpu(), want, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(got_heat.cpu(), want_heat, rtol=1e-3, atol=1e-3)


def test_tiny_detector_trains_under_autocast(device):
    """Forward and backward of the whole tiny detector under autocast (bf16 on CPU, fp16 on CUDA): the Warp ops
    take half inputs and keep their matrix math in float32; features stay close to the float32 ones."""
    torch.manual_seed(0)
    model = build_model("attbev-tiny").to(device)
    batch = sample.sample_batch(model.cfg.image_size, device=device)
    dtype = torch.bfloat16 if device.type == "cpu" else torch.float16
    with torch.no_grad():
        want = model.eval().extract_feat(batch)
        with torch.autocast(device.type, dtype=dtype):
            got = model.extract_feat(batch)
    assert torch.isfinite(got).all() and (got.float() - want).abs().max() < 0.05 * want.abs().max()
    model.train()
    with torch.autocast(device.type, dtype=dtype):
        out = model(batch)
    sum(v.float().mean() for v in out.values() if v.is_floating_point()).backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert len(grads) > 100 and all(torch.isfinite(g).all() for g in grads)


def test_tiny_detector_gradients_are_the_same_through_the_dispatcher():
    """A training step's gradients are bit-identical whether the Warp ops record their autograd formulas directly
    (plain eager: _mode.call's autograd.Function) or through the custom ops' autograd kernels (the dispatcher's
    path, which a profiler session forces: it has to see the ops)."""
    model = build_model("attbev-tiny").train()
    batch = sample.sample_batch(model.cfg.image_size)

    def grads():
        model.zero_grad()
        torch.manual_seed(0)
        loss = sum(v.float().mean() for v in model(batch).values() if v.is_floating_point())
        seen, todo = set(), [loss.grad_fn]
        while todo:  # the graph's nodes
            node = todo.pop()
            if node is not None and node not in seen:
                seen.add(node)
                todo += [n for n, _ in node.next_functions]
        nodes = {type(n).__name__ for n in seen}
        loss.backward()
        return [p.grad.clone() for p in model.parameters() if p.grad is not None], nodes

    direct, nodes = grads()
    assert {"attbev_bev_pool_directBackward", "attbev_cbam_apply_directBackward"} <= nodes, nodes
    with torch.profiler.profile() as prof:
        dispatched, nodes = grads()
    assert "GeneratedBackwardFor_attbev_bev_pool_defaultBackward" in nodes and not any("direct" in n for n in nodes)
    ops = {e.name for e in prof.events() if e.name.startswith("attbev::")}
    assert {"attbev::bev_pool_backward", "attbev::channel_pool_backward", "attbev::cbam_apply_backward"} <= ops, ops
    assert ops & {"attbev::sparse_conv", "attbev::sparse_conv_pairs"}, ops  # the encoder's algorithm on this device
    assert len(direct) == len(dispatched) > 100 and all(torch.equal(a, b) for a, b in zip(direct, dispatched))


@requires_cuda
def test_full_attbev_predicts_on_cuda():
    """The full-size AttBEV preset runs the bundled frame end to end on the GPU (random weights)."""
    torch.manual_seed(0)
    model = build_model("attbev").eval().cuda()
    (det,) = model.predict(sample.sample_batch(model.cfg.image_size, device="cuda"))
    assert det.boxes.is_cuda and det.boxes.shape[1] == 9 and 0 < det.boxes.shape[0] <= model.cfg.num_proposals
    assert torch.isfinite(det.boxes).all() and ((det.scores >= 0) & (det.scores <= 1)).all()


@pytest.mark.parametrize("preset", ["bevfusion-tiny", "attbev-tiny"])
def test_detector_on_reference_ops_matches_warp_ops(preset, device, monkeypatch):
    """``ops.reference_ops()`` runs the whole detector on the pure-torch references (no Warp launch at all) and
    gives the Warp model's BEV features and dense heatmap: the side-by-side `attbev bench model` relies on it."""
    from attbev_warp import ops
    from attbev_warp.ops import _warp

    torch.manual_seed(0)
    model = build_model(preset).eval().to(device)
    batch = sample.sample_batch(model.cfg.image_size, device=device)
    with torch.no_grad():
        want = model.extract_feat(batch)
        want_heat = model.bbox_head(want)["dense_heatmap"]

        def no_warp(*args, **kwargs):
            raise AssertionError("a Warp kernel ran inside reference_ops()")

        for name in ("launch", "radix_sort_pairs", "scan"):
            monkeypatch.setattr(_warp, name, no_warp)
        model.view_transform._plan = None
        with ops.reference_ops():
            assert ops.reference_enabled()
            got = model.extract_feat(batch)
            got_heat = model.bbox_head(got)["dense_heatmap"]
    assert not ops.reference_enabled()
    torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(got_heat, want_heat, rtol=1e-3, atol=1e-3)


def test_cuda_graphs_replace_frees_the_stages_other_graphs(monkeypatch):
    """replace=True (the view transform's graph per plan): a capture under a new key drops that name's other graphs,
    not other names'. Captures are faked (CPU): the policy, not CUDA, is under test."""
    from attbev_warp.nn.graphs import CUDAGraphs

    class Replayed:
        def replay(self):
            pass

    monkeypatch.setattr(CUDAGraphs, "_capture", staticmethod(lambda fn, inputs: (Replayed(), inputs, fn(*inputs))))
    graphs, x = CUDAGraphs(), torch.ones(2)
    graphs("view", lambda t: t * 2, x, key=(1,), replace=True)
    graphs("fuser", lambda t: t * 3, x, key=(1,))
    graphs("fuser", lambda t: t * 3, x, key=(2,))
    assert torch.equal(graphs("view", lambda t: t * 5, x, key=(2,), replace=True), x * 5)
    assert sorted(s[:2] for s in graphs._graphs) == [("fuser", (1,)), ("fuser", (2,)), ("view", (2,))]


@requires_cuda
@pytest.mark.parametrize("amp", [None, torch.float16])
def test_cuda_graphs_replay_the_eager_model(amp):
    """With cuda_graphs on, the fixed-shape stages replay graphs captured on the first call: the same outputs as
    eager, for a second frame with other images too (inputs are copied in, outputs copied out), and for another
    calibration (the view transform's graph reads the plan: it is captured again, replacing the old one)."""
    torch.manual_seed(0)
    model = build_model("attbev-tiny").eval().cuda()
    batch = sample.sample_batch(model.cfg.image_size, device="cuda")
    other = dict(batch, images=batch["images"].flip(-1))
    moved = dict(batch, camera2lidar=batch["camera2lidar"].clone())
    moved["camera2lidar"][..., 0, 3] += 1.0  # the cameras 1 m further forward: another plan
    with torch.no_grad(), torch.autocast("cuda", dtype=amp or torch.float32, enabled=amp is not None):
        want = [model(b)["dense_heatmap"] for b in (batch, other, moved)]
        model.cuda_graphs = True
        got = [model(b)["dense_heatmap"] for b in (batch, other, batch)]
        assert len(model._graphs) == 5  # image, view transform, fuser, decoder, head: captured once each
        got.append(model(moved)["dense_heatmap"])
    assert len(model._graphs) == 5  # the view transform's graph of the old plan is gone
    assert not torch.equal(want[0], want[1]) and not torch.equal(want[0], want[2])
    for g, w in zip(got, [want[0], want[1], want[0], want[2]]):
        torch.testing.assert_close(g, w, rtol=1e-3, atol=1e-3)
    model.cuda_graphs = False  # frees them
    assert len(model._graphs) == 0
