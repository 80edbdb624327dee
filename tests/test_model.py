"""Tests of model.DepthCompletionNet: exact parameter counts, shapes, output scaling, ablations."""
import json

import pytest
import torch
from torch import nn

from model import DepthCompletionNet, count_parameters, model_config

# Small networks keep the tests fast on a shared 2-core CPU.
TINY = dict(layers=18, width=8)


def arch(**kwargs):
    """Full-size network built on the meta device: architecture and counts only, no memory or init."""
    with torch.device("meta"):
        return DepthCompletionNet(**kwargs)


def make_batch(n_batch=2, height=32, width=48, seed=0):
    """Batch with every input key: d N x 1 x H x W metres (~5 % valid), rgb/g N x C x H x W 0..255."""
    gen = torch.Generator().manual_seed(seed)
    depth = torch.rand(n_batch, 1, height, width, generator=gen) * 80.0
    depth = depth * (torch.rand(n_batch, 1, height, width, generator=gen) < 0.05)
    rgb = torch.rand(n_batch, 3, height, width, generator=gen) * 255.0
    grey = (0.299 * rgb[:, :1] + 0.587 * rgb[:, 1:2] + 0.114 * rgb[:, 2:]).contiguous()
    return {"d": depth, "rgb": rgb, "g": grey}


# ------------------------------------------------------------------ parameter counts (reference)
@pytest.mark.parametrize("modality,layers,width,expected", [
    ("rgbd", 34, None, 26_108_193),
    ("rgbd", 18, None, 16_000_033),
    ("d", 34, 64, 26_107_329),
])
def test_exact_parameter_counts_of_reference(modality, layers, width, expected):
    assert count_parameters(arch(modality=modality, layers=layers, width=width)) == expected


def test_default_layer_table_channels():
    net = arch()
    assert (net.conv1_d[0].in_channels, net.conv1_d[0].out_channels) == (1, 16)
    assert (net.conv1_img[0].in_channels, net.conv1_img[0].out_channels) == (3, 48)
    assert [len(getattr(net, f"conv{k}")) for k in range(2, 6)] == [3, 4, 6, 3]
    assert [getattr(net, f"conv{k}")[0].conv1.stride for k in range(2, 6)] == [(1, 1)] + [(2, 2)] * 3
    assert net.conv2[0].downsample is None and net.conv3[0].downsample is not None
    assert (net.conv6[0].in_channels, net.conv6[0].out_channels, net.conv6[0].stride) == (512, 512, (2, 2))
    convts = {k: getattr(net, f"convt{k}")[0] for k in range(1, 6)}
    assert {k: (c.in_channels, c.out_channels) for k, c in convts.items()} == {
        5: (512, 256), 4: (768, 128), 3: (384, 64), 2: (192, 64), 1: (128, 64)}
    assert convts[1].stride == (1, 1) and all(convts[k].stride == (2, 2) for k in range(2, 6))
    final = net.convtf[0]
    assert (final.in_channels, final.out_channels, final.kernel_size) == (128, 1, (1, 1))
    assert final.bias is not None and len(net.convtf) == 1  # no BN, no activation
    assert net.total_stride == 16


def test_reference_state_dict_keys():
    keys = set(arch(layers=18).state_dict())
    for key in ("conv1_d.0.weight", "conv1_img.1.running_mean", "conv2.0.conv1.weight",
                "conv3.0.downsample.0.weight", "conv3.0.downsample.1.weight", "conv5.1.bn2.bias",
                "conv6.0.weight", "convt5.0.weight", "convt1.1.weight", "convtf.0.bias"):
        assert key in keys, key


def test_single_branch_gets_all_conv1_channels():
    assert DepthCompletionNet("d", **TINY).conv1_d[0].out_channels == 8
    assert DepthCompletionNet("rgb", **TINY).conv1_img[0].out_channels == 8
    assert not hasattr(DepthCompletionNet("rgb", **TINY), "conv1_d")
    assert DepthCompletionNet("g", **TINY).conv1_img[0].in_channels == 1


# ------------------------------------------------------------------ shapes and sizes
@pytest.mark.parametrize("modality", ["d", "rgb", "rgbd", "g", "gd"])
def test_output_shape_every_modality(modality):
    net = DepthCompletionNet(modality, **TINY).eval()
    batch = make_batch(n_batch=1, height=16, width=32)
    with torch.no_grad():
        out = net(batch)
    assert out.shape == (1, 1, 16, 32) and out.dtype == torch.float32
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("height,width", [(37, 101), (1, 1)])
def test_odd_sizes_are_padded_and_cropped(height, width):
    net = DepthCompletionNet("rgbd", **TINY)
    out = net(make_batch(n_batch=2, height=height, width=width))
    assert out.shape == (2, 1, height, width)


def test_internal_padding_is_zero_depth_and_replicated_image():
    # Padding by hand to 48 x 112 (multiples of 16) the way the network documents must give the
    # same prediction on the original 37 x 101 pixels as letting the network pad internally.
    net = DepthCompletionNet("rgbd", **TINY).eval()
    batch = make_batch(n_batch=1, height=37, width=101)
    padded = {"d": torch.nn.functional.pad(batch["d"], (0, 11, 0, 11)),
              "rgb": torch.nn.functional.pad(batch["rgb"], (0, 11, 0, 11), mode="replicate")}
    with torch.no_grad():
        out = net.raw_output(batch)
        ref = net.raw_output(padded)[:, :, :37, :101]
    assert torch.allclose(out, ref, rtol=1e-5, atol=1e-9)


# ------------------------------------------------------------------ output scaling and clipping
def _net_with_spread_output(**kwargs):
    """Tiny net whose raw output straddles tau / output_scale (so clipping has work to do)."""
    net = DepthCompletionNet("rgbd", **TINY, **kwargs)
    with torch.no_grad():
        net.convtf[0].weight.normal_(0.0, 0.05)
        net.convtf[0].bias.fill_(net.min_depth / net.output_scale)
    return net


def test_eval_clips_below_tau():
    net = _net_with_spread_output(min_depth=0.9).eval()
    batch = make_batch()
    with torch.no_grad():
        raw = net.raw_output(batch)
        out = net(batch)
    scaled = 100.0 * raw
    assert (scaled < 0.9).any() and (scaled > 0.9).any()
    assert out.min().item() == pytest.approx(0.9, abs=1e-6)
    assert torch.equal(out[scaled <= 0.9], torch.full_like(out[scaled <= 0.9], 0.9))
    assert torch.allclose(out[scaled > 0.9], scaled[scaled > 0.9], atol=1e-5)


def test_custom_tau_and_scale():
    net = _net_with_spread_output(min_depth=2.0, output_scale=10.0).eval()
    batch = make_batch()
    with torch.no_grad():
        out = net(batch)
        raw = net.raw_output(batch)
    assert torch.allclose(out, torch.clamp(10.0 * raw, min=2.0), atol=1e-6)


def test_train_mode_scales_by_100_without_clipping():
    net = _net_with_spread_output().train()
    batch = make_batch()
    with torch.no_grad():
        out = net(batch)
        raw = net.raw_output(batch)
    assert torch.allclose(out, 100.0 * raw, atol=1e-6)
    assert out.min().item() < 0.9


# ------------------------------------------------------------------ ablation options
def test_skip_off_drops_concatenations():
    net = arch(skip=False)
    # Removed skip channels: convt4 512, convt3 256, convt2 128, convt1 64 (3x3) and final 64 (1x1).
    removed = 512 * 128 * 9 + 256 * 64 * 9 + 128 * 64 * 9 + 64 * 64 * 9 + 64
    assert count_parameters(net) == 26_108_193 - removed
    assert net.convt4[0].in_channels == 256 and net.convtf[0].in_channels == 64
    small = DepthCompletionNet(skip=False, **TINY)
    assert small(make_batch(height=20, width=30)).shape == (2, 1, 20, 30)


def test_pairs_4_and_3_drop_deepest_stages():
    net4 = arch(pairs=4)
    assert not hasattr(net4, "conv6") and not hasattr(net4, "convt5")
    assert net4.convt4[0].in_channels == 512 and net4.total_stride == 8
    # conv6 (conv + BN), convt5 (convt + BN) and convt4's 256 skip input channels are gone.
    removed = (512 * 512 * 9 + 1024) + (512 * 256 * 9 + 512) + 256 * 128 * 9
    assert count_parameters(net4) == 26_108_193 - removed
    net3 = arch(pairs=3)
    assert not hasattr(net3, "conv5") and not hasattr(net3, "convt4")
    assert net3.convt3[0].in_channels == 256 and net3.total_stride == 4
    assert count_parameters(net3) < count_parameters(net4)
    for pairs in (3, 4):
        tiny = DepthCompletionNet(pairs=pairs, **TINY)
        assert tiny(make_batch(height=19, width=21)).shape == (2, 1, 19, 21)


def test_width_scales_all_layers():
    net = arch(modality="rgbd", layers=34, width=32)
    assert (net.conv1_d[0].out_channels, net.conv1_img[0].out_channels) == (8, 24)
    assert [getattr(net, f"conv{k}")[-1].conv2.out_channels for k in range(2, 6)] == [32, 64, 128, 256]
    assert net.convt4[0].in_channels == 384 and net.convtf[0].in_channels == 64
    assert 5.5e6 < count_parameters(net) < 0.26 * 26_108_193  # ~1/4 of the width-64 network
    assert arch(modality="d").to_config()["width"] == 32
    assert arch(modality="gd").to_config()["width"] == 64
    tiny = DepthCompletionNet("rgbd", layers=18, width=16)
    assert (tiny.conv1_d[0].out_channels, tiny.conv1_img[0].out_channels) == (4, 12)


def test_depth_fraction_split():
    net = arch(modality="rgbd", layers=18, width=64, depth_fraction=0.5)
    assert (net.conv1_d[0].out_channels, net.conv1_img[0].out_channels) == (32, 32)
    with pytest.raises(ValueError, match="depth_fraction"):
        DepthCompletionNet("rgbd", layers=18, width=2, depth_fraction=0.1)


def test_maxpool_doubles_stride_and_works_at_odd_sizes():
    plain = DepthCompletionNet(**TINY)
    pooled = DepthCompletionNet(maxpool=True, **TINY)
    assert pooled.total_stride == 2 * plain.total_stride == 32
    assert pooled.convt1[0].stride == (2, 2)
    assert count_parameters(pooled) == count_parameters(plain)
    for height, width in ((37, 101), (19, 33)):
        assert pooled(make_batch(height=height, width=width)).shape == (2, 1, height, width)


def test_dropout_active_only_in_train_mode():
    batch = make_batch(height=16, width=16)
    net = DepthCompletionNet(dropout=0.5, **TINY)
    assert sum(isinstance(m, nn.Dropout2d) for m in net.modules()) == 1
    torch.manual_seed(0)
    assert not torch.allclose(net(batch), net(batch))
    net.eval()
    with torch.no_grad():
        assert torch.equal(net(batch), net(batch))
    plain = DepthCompletionNet(**TINY)
    assert not any(isinstance(m, nn.Dropout2d) for m in plain.modules())
    assert torch.equal(plain(batch), plain(batch))  # train mode without dropout is deterministic


def test_activation_option():
    leaky = DepthCompletionNet(**TINY)
    relu = DepthCompletionNet(activation="relu", **TINY)
    assert isinstance(leaky.conv6[2], nn.LeakyReLU) and leaky.conv6[2].negative_slope == 0.2
    assert isinstance(relu.conv6[2], nn.ReLU)
    assert not any(isinstance(m, nn.LeakyReLU) for m in relu.modules())
    assert isinstance(leaky.conv2[0].relu, nn.ReLU)  # residual blocks keep ReLU
    assert relu(make_batch(height=16, width=16)).shape == (2, 1, 16, 16)


# ------------------------------------------------------------------ init and gradients
def test_init_statistics():
    net = DepthCompletionNet(layers=18)
    weights = torch.cat([m.weight.flatten() for m in net.modules()
                         if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))])
    assert weights.std().item() == pytest.approx(1e-3, rel=0.02)
    assert abs(weights.mean().item()) < 1e-5
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            assert torch.equal(m.weight, torch.ones_like(m.weight))
            assert torch.equal(m.bias, torch.zeros_like(m.bias))
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)) and m.bias is not None:
            assert torch.equal(m.bias, torch.zeros_like(m.bias))
    other = DepthCompletionNet(init_std=0.01, **TINY)
    assert other.conv3[0].conv1.weight.std().item() == pytest.approx(0.01, rel=0.1)


def test_init_depth_sets_the_untrained_prediction():
    batch = {"rgb": torch.rand(2, 3, 16, 32) * 255, "d": torch.rand(2, 1, 16, 32) * 30}
    torch.manual_seed(0)
    reference = DepthCompletionNet(**TINY).train()
    torch.manual_seed(0)
    started = DepthCompletionNet(init_depth=12.5, **TINY).train()
    assert started.convtf[0].bias.item() == pytest.approx(12.5 / started.output_scale)
    assert reference.convtf[0].bias.item() == 0.0
    with torch.no_grad():
        offset = started(batch) - reference(batch)
    assert torch.allclose(offset, torch.full_like(offset, 12.5), atol=1e-4)
    assert DepthCompletionNet.from_config(started.to_config()).convtf[0].bias.item() == pytest.approx(0.125)


def test_only_final_conv_has_bias():
    biased = [name for name, m in arch(layers=18).named_modules()
              if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)) and m.bias is not None]
    assert biased == ["convtf.0"]


@pytest.mark.parametrize("kwargs", [dict(), dict(skip=False, pairs=3, maxpool=True, dropout=0.2)])
def test_gradients_reach_all_parameters(kwargs):
    net = DepthCompletionNet("rgbd", layers=18, width=8, **kwargs).train()
    target = torch.rand(2, 1, 24, 40) * 50.0
    loss = ((net(make_batch(height=24, width=40)) - target) ** 2).mean()
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


# ------------------------------------------------------------------ memory format and autocast
def test_channels_last_matches_contiguous():
    net = DepthCompletionNet(**TINY).eval()
    batch = make_batch(height=16, width=32)
    with torch.no_grad():
        ref = net(batch)
        net_cl = net.to(memory_format=torch.channels_last)
        out = net_cl({k: v.contiguous(memory_format=torch.channels_last) for k, v in batch.items()})
    assert torch.allclose(out, ref, rtol=1e-4, atol=1e-5)
    net_cl.train()
    net_cl(make_batch(height=13, width=19)).sum().backward()


def test_autocast_bf16_cpu_returns_float32():
    net = _net_with_spread_output().eval()
    batch = make_batch(height=16, width=32)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(batch)
    assert out.dtype == torch.float32 and out.shape == (2, 1, 16, 32)
    assert out.min().item() == pytest.approx(0.9, abs=1e-6)
    with torch.no_grad():
        ref = net(batch)
    assert (out - ref).abs().mean() < 0.1 * ref.abs().mean()


def test_autocast_bf16_leaves_the_paper_networks_depth_at_float32_precision():
    """The last conv runs in float32 under autocast: bf16's 8 significant bits would round depths beyond
    25 m to 20-40 cm steps (about 350 distinct values in a map instead of thousands)."""
    net = _net_with_spread_output().eval()
    batch = make_batch(height=16, width=32)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        raw = net.raw_output(batch)
    assert raw.dtype == torch.float32
    assert not torch.equal(raw, raw.to(torch.bfloat16).float())  # not bf16 values cast up


# ------------------------------------------------------------------ config round trip
def test_from_config_round_trip():
    net = DepthCompletionNet("gd", layers=18, width=16, depth_fraction=0.5, skip=False, pairs=4,
                             maxpool=True, dropout=0.1, activation="relu", min_depth=1.5,
                             output_scale=50.0, init_std=2e-3)
    text = json.dumps(net.to_config())
    clone = DepthCompletionNet.from_config(json.loads(text))
    assert clone.to_config() == net.to_config()
    assert DepthCompletionNet.from_config(text).to_config() == net.to_config()
    clone.load_state_dict(net.state_dict())  # same architecture: strict load succeeds
    assert count_parameters(clone) == count_parameters(net)
    assert model_config("d")["width"] == 32
    assert DepthCompletionNet.from_config(model_config("rgbd", **TINY)).to_config() == \
        DepthCompletionNet("rgbd", **TINY).to_config()
    with pytest.raises(ValueError, match="bogus"):
        DepthCompletionNet.from_config({"modality": "d", "bogus": 1})


# ------------------------------------------------------------------ errors
def test_unknown_modality():
    with pytest.raises(ValueError, match="unknown modality 'rgbdx'"):
        DepthCompletionNet("rgbdx")


@pytest.mark.parametrize("kwargs,word", [
    (dict(layers=50), "layers"), (dict(pairs=6), "pairs"), (dict(width=0), "width"),
    (dict(dropout=1.0), "dropout"), (dict(activation="elu"), "activation"),
    (dict(depth_fraction=1.0), "depth_fraction"), (dict(init_depth=-1.0), "init_depth"),
    (dict(init_depth=float("nan")), "init_depth")])
def test_bad_constructor_arguments(kwargs, word):
    with pytest.raises(ValueError, match=word):
        DepthCompletionNet(**kwargs)


@pytest.mark.parametrize("modality,missing", [("rgbd", "d"), ("rgbd", "rgb"), ("gd", "g"), ("d", "d")])
def test_missing_batch_key_is_named(modality, missing):
    net = DepthCompletionNet(modality, **TINY)
    batch = make_batch(height=8, width=8)
    del batch[missing]
    with pytest.raises(ValueError, match=f"missing key '{missing}'"):
        net(batch)


def test_wrong_channels_and_shapes():
    net = DepthCompletionNet("rgbd", **TINY)
    batch = make_batch(height=8, width=8)
    with pytest.raises(ValueError, match=r"batch\['rgb'\] must have 3 channel"):
        net({"d": batch["d"], "rgb": batch["g"]})
    with pytest.raises(ValueError, match=r"batch\['d'\] must have 1 channel"):
        net({"d": batch["rgb"], "rgb": batch["rgb"]})
    with pytest.raises(ValueError, match=r"batch\['d'\] must be an N x 1 x H x W"):
        net({"d": batch["d"][0], "rgb": batch["rgb"]})
    with pytest.raises(ValueError, match="disagree"):
        net({"d": batch["d"][:, :, :4], "rgb": batch["rgb"]})
