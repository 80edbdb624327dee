"""Sparse-to-dense depth completion network (Ma, Cavalheiro & Karaman, ICRA 2019).

An encoder-decoder with a ResNet-18/34 encoder (BasicBlock, written here) and transposed-conv
decoder with skip connections. Depth ("d", metres) and image ("rgb"/"g", 0..255) enter through
separate 3x3 first convolutions whose outputs are concatenated.

Layer table at the defaults (``width`` w = 64, ``layers`` = 34, ``pairs`` = 5); "/s" is the
resolution relative to the (padded) input:

    conv1   depth conv 1 -> w/4 and image conv 3|1 -> 3w/4, concatenated: w      /1
    conv2   ResNet stage 1, w channels, stride 1                                 /1
    conv3   ResNet stage 2, 2w                                                    /2
    conv4   ResNet stage 3, 4w                                                    /4
    conv5   ResNet stage 4, 8w                                                    /8
    conv6   3x3 stride-2 conv 8w -> 8w                                            /16
    convt5  8w -> 4w, cat conv5 -> 12w                                            /8
    convt4  12w -> 2w, cat conv4 -> 6w                                            /4
    convt3  6w -> w, cat conv3 -> 3w                                              /2
    convt2  3w -> w, cat conv2 -> 2w                                              /1
    convt1  2w -> w (stride 1), cat conv1 -> 2w                                   /1
    convtf  1x1 conv 2w -> 1, no BN, no activation

Encoder-decoder pairs: pair k (k = 1..5) is the encoder layer conv(k+1) together with the decoder
layer convt(k), whose output is concatenated with conv(k). ``pairs`` = P keeps pairs 1..P, i.e. the
encoder is conv1..conv(P+1) and the decoder convt(P)..convt1, with convt(P) fed by conv(P+1):
    P = 5: conv1..conv6, convt5..convt1 (total stride 16, the reference);
    P = 4: conv1..conv5, convt4..convt1 (no conv6/convt5; convt4 takes conv5's 8w; stride 8);
    P = 3: conv1..conv4, convt3..convt1 (also no conv5/convt4; convt3 takes conv4's 4w; stride 4).
``maxpool`` = True inserts a 3x3 stride-2 max-pool after conv1 (as in the ResNet stem), so every
later layer runs at half the resolution and the total stride doubles; the decoder then upsamples
once more by making convt1 a stride-2 transposed conv, whose full-resolution output is
concatenated with conv1 as usual (no bilinear upsampling; same parameter count).

State-dict keys follow the reference implementation (conv1_d.0.weight, conv2.0.conv1.weight,
conv2.0.downsample.0.weight, convtf.0.bias, ...).
"""
from __future__ import annotations

import json
import math
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from scaffold import (SCAFFOLD_HEADS, SCAFFOLDS, apply_residual, head_candidates, line_candidates, local_candidates,
                      scaffold_fill, select_depth)

MODALITIES = ("d", "rgb", "rgbd", "g", "gd")
BLOCKS_PER_STAGE = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
MAX_PAIRS = 5
ACTIVATIONS = ("leaky_relu", "relu")
LEAKY_SLOPE = 0.2
# Input channels of each batch key (conventions.md, batch dictionary).
KEY_CHANNELS = {"d": 1, "rgb": 3, "g": 1}


def _image_key(modality: str) -> str | None:
    """Batch key of the image branch of ``modality`` ("rgb", "g"), or None for depth only."""
    if modality.startswith("rgb"):
        return "rgb"
    if modality.startswith("g"):
        return "g"
    return None


def _uses_depth(modality: str) -> bool:
    """Whether ``modality`` has the sparse depth input "d"."""
    return modality.endswith("d")


def required_keys(modality: str) -> tuple[str, ...]:
    """Batch keys that ``forward`` needs for ``modality`` (image key first, then "d")."""
    _check_modality(modality)
    keys = [k for k in (_image_key(modality),) if k is not None]
    if _uses_depth(modality):
        keys.append("d")
    return tuple(keys)


def _check_modality(modality: Any) -> None:
    if modality not in MODALITIES:
        raise ValueError(f"unknown modality {modality!r}: expected one of {', '.join(MODALITIES)}")


def model_config(modality: str = "rgbd", layers: int = 34, width: int | None = None,
                 depth_fraction: float = 0.25, skip: bool = True, pairs: int = 5,
                 maxpool: bool = False, dropout: float = 0.0, activation: str = "leaky_relu",
                 min_depth: float = 0.9, output_scale: float = 100.0,
                 init_std: float = 1e-3, init_depth: float = 0.0, scaffold: str = "none",
                 scaffold_head: str = "residual", head_residual: bool = True) -> dict[str, Any]:
    """Validate the constructor arguments and return them as a plain JSON-able dict.

    ``width`` = None is resolved here (32 for modality "d", else 64), so the dict is explicit.
    Arguments are documented in ``DepthCompletionNet``. Raises ValueError naming a bad argument.
    """
    _check_modality(modality)
    if layers not in BLOCKS_PER_STAGE:
        raise ValueError(f"layers must be one of {sorted(BLOCKS_PER_STAGE)}, got {layers!r}")
    if width is None:
        width = 32 if modality == "d" else 64
    if isinstance(width, bool) or not isinstance(width, int) or width < 1:
        raise ValueError(f"width must be a positive int, got {width!r}")
    if not 0.0 < float(depth_fraction) < 1.0:
        raise ValueError(f"depth_fraction must be in (0, 1), got {depth_fraction!r}")
    if _image_key(modality) is not None and _uses_depth(modality):
        _split_channels(width, float(depth_fraction))  # raises if the split leaves a branch empty
    if isinstance(pairs, bool) or not isinstance(pairs, int) or not 1 <= pairs <= MAX_PAIRS:
        raise ValueError(f"pairs must be an int in 1..{MAX_PAIRS}, got {pairs!r}")
    if not 0.0 <= float(dropout) < 1.0:
        raise ValueError(f"dropout must be a probability in [0, 1), got {dropout!r}")
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {ACTIVATIONS}, got {activation!r}")
    for name, value in (("min_depth", min_depth), ("output_scale", output_scale)):
        if not math.isfinite(float(value)) or float(value) < 0:
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    if not math.isfinite(float(init_std)) or float(init_std) <= 0:
        raise ValueError(f"init_std must be a finite number > 0, got {init_std!r}")
    if not math.isfinite(float(init_depth)) or float(init_depth) < 0:
        raise ValueError(f"init_depth must be a finite number >= 0 (metres), got {init_depth!r}")
    if scaffold not in SCAFFOLDS:
        raise ValueError(f"scaffold must be one of {SCAFFOLDS}, got {scaffold!r}")
    if scaffold != "none" and not _uses_depth(modality):
        raise ValueError(f"scaffold {scaffold!r} fills the sparse depth: modality {modality!r} has none")
    if scaffold_head not in SCAFFOLD_HEADS:
        raise ValueError(f"scaffold_head must be one of {SCAFFOLD_HEADS}, got {scaffold_head!r}")
    if scaffold_head != "residual" and scaffold == "none":
        raise ValueError(f"scaffold_head {scaffold_head!r} refines a scaffold: scaffold 'none' has none")
    if not isinstance(head_residual, bool):
        raise ValueError(f"head_residual must be a bool, got {head_residual!r}")
    return {"modality": modality, "layers": int(layers), "width": int(width),
            "depth_fraction": float(depth_fraction), "skip": bool(skip), "pairs": int(pairs),
            "maxpool": bool(maxpool), "dropout": float(dropout), "activation": activation,
            "min_depth": float(min_depth), "output_scale": float(output_scale),
            "init_std": float(init_std), "init_depth": float(init_depth), "scaffold": scaffold,
            "scaffold_head": scaffold_head, "head_residual": head_residual}


def _split_channels(width: int, depth_fraction: float) -> tuple[int, int]:
    """conv1 channels (depth branch, image branch) for a two-branch modality; they sum to width."""
    n_depth = int(round(width * depth_fraction))
    if not 1 <= n_depth <= width - 1:
        raise ValueError(f"depth_fraction={depth_fraction} of width={width} leaves a conv1 branch "
                         f"with no channels ({n_depth} depth / {width - n_depth} image)")
    return n_depth, width - n_depth


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of scalar parameters of ``model`` (buffers such as BN running stats excluded)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def _activation(name: str) -> nn.Module:
    """The activation used outside the residual blocks: "leaky_relu" (slope 0.2) or "relu"."""
    return nn.LeakyReLU(LEAKY_SLOPE, inplace=True) if name == "leaky_relu" else nn.ReLU(inplace=True)


def conv_bn_act(n_in: int, n_out: int, kernel_size: int, stride: int, activation: str) -> nn.Sequential:
    """kxk conv (bias=False, "same" padding) + BN + activation; keys .0 conv, .1 BN, .2 act."""
    return nn.Sequential(
        nn.Conv2d(n_in, n_out, kernel_size, stride, padding=kernel_size // 2, bias=False),
        nn.BatchNorm2d(n_out), _activation(activation))


def convt_bn_act(n_in: int, n_out: int, stride: int, activation: str) -> nn.Sequential:
    """3x3 transposed conv (bias=False) + BN + activation.

    stride 2 (padding 1, output_padding 1) maps h x w to exactly 2h x 2w; stride 1 keeps the size.
    """
    return nn.Sequential(
        nn.ConvTranspose2d(n_in, n_out, 3, stride, padding=1, output_padding=stride - 1, bias=False),
        nn.BatchNorm2d(n_out), _activation(activation))


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv+BN, identity (or 1x1 conv+BN) shortcut, ReLU.

    Input N x n_in x H x W -> output N x n_out x ceil(H/stride) x ceil(W/stride).
    """

    def __init__(self, n_in: int, n_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(n_in, n_out, 3, stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(n_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(n_out, n_out, 3, 1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(n_out)
        self.downsample = None
        if stride != 1 or n_in != n_out:
            self.downsample = nn.Sequential(nn.Conv2d(n_in, n_out, 1, stride, bias=False),
                                            nn.BatchNorm2d(n_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


def resnet_stage(n_in: int, n_out: int, n_blocks: int, stride: int) -> nn.Sequential:
    """``n_blocks`` BasicBlocks; only the first one changes resolution/channels."""
    blocks = [BasicBlock(n_in, n_out, stride)]
    blocks += [BasicBlock(n_out, n_out, 1) for _ in range(n_blocks - 1)]
    return nn.Sequential(*blocks)


def _no_tf32(x: torch.Tensor):
    """A context without TF32 convolutions for CUDA tensors (cuDNN's default on Ampere and later), a no-op
    elsewhere (and so in a program exported on the CPU)."""
    import contextlib
    if not x.is_cuda:
        return contextlib.nullcontext()
    cudnn = torch.backends.cudnn
    return cudnn.flags(enabled=cudnn.enabled, benchmark=cudnn.benchmark, deterministic=cudnn.deterministic,
                       allow_tf32=False)


class DepthCompletionNet(nn.Module):
    """Encoder-decoder depth completion network (see the module docstring for the layer table).

    Args:
        modality: "d", "rgb", "rgbd", "g" or "gd": which batch keys are inputs.
        layers: ResNet depth of the encoder, 18 or 34.
        width: channels of conv1 and the first residual stage; stages have width x {1, 2, 4, 8},
            the decoder scales accordingly. None = 32 for modality "d", else 64 (the paper's).
        depth_fraction: share of conv1's channels given to the depth branch when both depth and
            image are inputs (0.25 -> 16/48 at width 64 and 8/24 at width 32; 0.5 -> 32/32).
            A single-branch modality gives all ``width`` channels to its one branch. The reference
            code splits "gd" 32/32 (depth_fraction=0.5; same parameter count as 16/48).
        skip: concatenate encoder features into the decoder (False: plain decoder, fewer channels).
        pairs: number of encoder-decoder pairs, 1..5 (paper: 3, 4, 5; see module docstring).
        maxpool: 3x3 stride-2 max-pool after conv1; convt1 then upsamples by 2.
        dropout: Dropout2d probability after every decoder transposed conv (0 = none).
        activation: "leaky_relu" (slope 0.2, the reference) or "relu" (the paper) outside the
            residual blocks; the residual blocks always use ReLU.
        min_depth: tau, metres: in eval mode predictions below it are clipped to it.
        output_scale: the raw output is multiplied by this (metres per raw unit).
        init_std: std of the zero-mean Gaussian init of all conv weights.
        init_depth: metres: the final conv's bias starts at ``init_depth / output_scale``, so the
            untrained network predicts about this depth everywhere. 0 (the reference) starts at 0 m:
            Adam then moves the output by only about ``output_scale x lr`` metres per step, which
            costs a short run its first tens of steps just to reach the scene's depth range.
        scaffold: "none" (the paper's network), "nearest", "ipbasic" or "lines" (beyond the paper;
            ``scaffold.py``): the fill of the input LiDAR is a second channel of the depth branch and
            the output is ``fill x exp(r)`` with the final conv ``r`` initialised to zero, so the
            untrained network outputs the fill exactly; ``output_scale`` and ``init_depth`` are then
            unused. Where the fill is empty (no LiDAR at all) the base is ``max(init_depth, min_depth)``.
        scaffold_head: with a scaffold, "residual" (fill x exp(r)) or "select" (``scaffold.py``: the
            network also blends the farthest / nearest LiDAR depths of 5, 9 and 15 px windows, which
            are extra depth inputs, through a softmax and a gate; the untrained network still
            outputs the fill exactly), or "lines" (the same softmax and gate over the depths of the two
            scan lines above and the two below each pixel, ``scaffold.line_candidates``: sparse LiDARs).
        head_residual: with the select or lines head, False drops its log-depth residual ``r`` (the output is the
            gated blend of the candidates alone; the channel stays, so weights load either way). Why: on real
            frames a residual learned in a few hundred steps adds a ~1 % depth noise everywhere, which costs the
            fill's MAE at 64 lines 40 % (docs/sparse_lidar.md).
    """

    # where the scaffold is filled (scaffold.FILL_BACKENDS), not part of the network's config: the deployed module
    # (deploy.py) sets "torch" on its network, so that the exported program has no OpenCV in it
    fill_backend = "auto"

    def __init__(self, modality: str = "rgbd", layers: int = 34, width: int | None = None,
                 depth_fraction: float = 0.25, skip: bool = True, pairs: int = 5,
                 maxpool: bool = False, dropout: float = 0.0, activation: str = "leaky_relu",
                 min_depth: float = 0.9, output_scale: float = 100.0, init_std: float = 1e-3,
                 init_depth: float = 0.0, scaffold: str = "none", scaffold_head: str = "residual",
                 head_residual: bool = True):
        super().__init__()
        cfg = model_config(modality=modality, layers=layers, width=width,
                           depth_fraction=depth_fraction, skip=skip, pairs=pairs, maxpool=maxpool,
                           dropout=dropout, activation=activation, min_depth=min_depth,
                           output_scale=output_scale, init_std=init_std, init_depth=init_depth,
                           scaffold=scaffold, scaffold_head=scaffold_head, head_residual=head_residual)
        self._config = cfg
        self.modality = modality
        self.image_key = _image_key(modality)
        self.use_depth = _uses_depth(modality)
        self.skip = cfg["skip"]
        self.pairs = cfg["pairs"]
        self.min_depth = cfg["min_depth"]
        self.output_scale = cfg["output_scale"]
        self.scaffold = cfg["scaffold"]
        self.head = cfg["scaffold_head"]
        self.select = self.head != "residual"  # select / lines: a softmax over candidate depths
        self.head_residual = cfg["head_residual"]
        self.scaffold_floor = max(cfg["init_depth"], cfg["min_depth"], 1e-3)  # metres, where the fill is empty
        w, act = cfg["width"], activation
        # Total downsampling factor: conv3..conv(P+1) halve each (P - 1 of them), max-pool once more.
        self.total_stride = 2 ** (self.pairs - 1 + int(cfg["maxpool"]))

        self._build_conv1(w, cfg["depth_fraction"], act)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1) if cfg["maxpool"] else None
        enc_channels = self._build_encoder(w, BLOCKS_PER_STAGE[layers], act)
        dec_out = self._build_decoder(w, enc_channels, act, convt1_stride=2 if cfg["maxpool"] else 1)
        self.dropout = nn.Dropout2d(cfg["dropout"]) if cfg["dropout"] > 0 else None
        n_final = dec_out[1] + (enc_channels[1] if self.skip else 0)
        n_out = head_candidates(self.head) + 2 if self.select else 1  # select / lines: r, gate, K logits
        self.convtf = nn.Sequential(nn.Conv2d(n_final, n_out, 1, bias=True))
        self.reset_parameters(cfg["init_std"], cfg["init_depth"])

    # ----------------------------------------------------------------------------- building
    def _build_conv1(self, width: int, depth_fraction: float, activation: str) -> None:
        """conv1_d (1 -> n_d) and/or conv1_img (3|1 -> n_img), n_d + n_img = width."""
        if self.use_depth and self.image_key is not None:
            n_depth, n_image = _split_channels(width, depth_fraction)
        else:
            n_depth = n_image = width
        if self.use_depth:
            # sparse depth (+ its fill (+ the select head's other candidates))
            n_channels = (KEY_CHANNELS["d"] + (self.scaffold != "none")
                          + max(head_candidates(self.head) - 1, 0))
            self.conv1_d = conv_bn_act(n_channels, n_depth, 3, 1, activation)
        if self.image_key is not None:
            self.conv1_img = conv_bn_act(KEY_CHANNELS[self.image_key], n_image, 3, 1, activation)

    def _build_encoder(self, width: int, blocks: tuple[int, ...], activation: str) -> dict[int, int]:
        """conv2..conv(P+1); returns {k: output channels of conv(k)} for k = 1..P+1."""
        channels = {1: width, 2: width, 3: 2 * width, 4: 4 * width, 5: 8 * width, 6: 8 * width}
        for k in range(2, min(self.pairs + 1, 5) + 1):
            stride = 1 if k == 2 else 2
            setattr(self, f"conv{k}", resnet_stage(channels[k - 1], channels[k], blocks[k - 2], stride))
        if self.pairs == MAX_PAIRS:
            self.conv6 = conv_bn_act(channels[5], channels[6], 3, 2, activation)
        return {k: channels[k] for k in range(1, self.pairs + 2)}

    def _build_decoder(self, width: int, enc_channels: dict[int, int], activation: str,
                       convt1_stride: int) -> dict[int, int]:
        """convt(P)..convt1; returns {k: output channels of convt(k)}."""
        dec_out = {5: 4 * width, 4: 2 * width, 3: width, 2: width, 1: width}
        n_in = enc_channels[self.pairs + 1]
        for k in range(self.pairs, 0, -1):
            stride = 2 if k > 1 else convt1_stride
            setattr(self, f"convt{k}", convt_bn_act(n_in, dec_out[k], stride, activation))
            n_in = dec_out[k] + (enc_channels[k] if self.skip else 0)
        return {k: dec_out[k] for k in range(1, self.pairs + 1)}

    def reset_parameters(self, init_std: float, init_depth: float = 0.0) -> None:
        """Convs ~ N(0, init_std^2) with zero bias; BN weight 1, bias 0 (the reference's init); then
        the final conv's bias = ``init_depth / output_scale`` (metres -> raw units)."""
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.normal_(m.weight, 0.0, init_std)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if self.scaffold != "none":  # r = 0: the untrained network outputs the scaffold exactly
            nn.init.zeros_(self.convtf[0].weight)
        elif self.output_scale > 0:
            nn.init.constant_(self.convtf[0].bias, init_depth / self.output_scale)

    # ----------------------------------------------------------------------------- config
    def to_config(self) -> dict[str, Any]:
        """Constructor kwargs as a plain JSON-able dict (``width`` resolved)."""
        return dict(self._config)

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | str) -> "DepthCompletionNet":
        """Build a network from ``to_config()``'s dict (or its JSON string)."""
        if isinstance(config, str):
            config = json.loads(config)
        if not isinstance(config, Mapping):
            raise ValueError(f"config must be a dict of constructor kwargs, got {type(config).__name__}")
        unknown = sorted(set(config) - set(model_config()))
        if unknown:
            raise ValueError(f"unknown DepthCompletionNet config key(s): {', '.join(unknown)}")
        return cls(**config)

    # ----------------------------------------------------------------------------- forward
    def _inputs(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The batch tensors this modality needs, checked: all N x C x H x W with equal N, H, W."""
        if not isinstance(batch, Mapping):
            raise ValueError(f"batch must be a dict of tensors, got {type(batch).__name__}")
        inputs = {}
        for key in required_keys(self.modality):
            if key not in batch:
                raise ValueError(f"batch is missing key {key!r}, required by modality {self.modality!r}")
            x = batch[key]
            if not isinstance(x, torch.Tensor) or x.dim() != 4:
                shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(f"batch[{key!r}] must be an N x {KEY_CHANNELS[key]} x H x W tensor, got {shape}")
            if x.shape[1] != KEY_CHANNELS[key]:
                raise ValueError(f"batch[{key!r}] must have {KEY_CHANNELS[key]} channel(s), got shape {tuple(x.shape)}")
            inputs[key] = x
        shapes = {key: (x.shape[0],) + tuple(x.shape[2:]) for key, x in inputs.items()}
        first = next(iter(shapes.values()))
        if any(shape != first for shape in shapes.values()):  # not a set: symbolic sizes (torch.export) do not hash
            raise ValueError(f"batch tensors disagree in N, H, W: {shapes}")
        return inputs

    def _pad(self, x: torch.Tensor, key: str) -> torch.Tensor:
        """Pad N x C x H x W at bottom/right to multiples of ``total_stride``.

        Depth is zero-padded (0 = no measurement); images replicate their border.
        """
        height, width = x.shape[-2:]
        stride = self.total_stride  # the padded size written as stride x k, a form symbolic sizes can divide
        pad_h = (height + stride - 1) // stride * stride - height
        pad_w = (width + stride - 1) // stride * stride - width
        # No early return for a zero pad: with symbolic sizes (torch.export) the test would fix the
        # exported program to sizes that are, or are not, multiples of the stride.
        mode = "constant" if key == "d" else "replicate"
        return F.pad(x, (0, pad_w, 0, pad_h), mode=mode)

    def _conv1(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """N x width x H x W features of the depth and/or image first convolutions."""
        dtype = next(self.parameters()).dtype
        features = []
        if self.use_depth:
            features.append(self.conv1_d(self._pad(inputs["d"].to(dtype), "d")))
        if self.image_key is not None:
            image = self._pad(inputs[self.image_key].to(dtype), self.image_key)
            features.append(self.conv1_img(image))
        return features[0] if len(features) == 1 else torch.cat(features, dim=1)

    def _decoder_step(self, k: int, x: torch.Tensor, skips: dict[int, torch.Tensor]) -> torch.Tensor:
        """convt(k) (+ dropout) on N x C x h x w, then concatenation with conv(k)'s features skips[k]."""
        x = getattr(self, f"convt{k}")(x)
        if self.dropout is not None:
            x = self.dropout(x)
        return torch.cat((x, skips[k]), dim=1) if self.skip else x

    def fill(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor | None:
        """The scaffold of ``batch["d"]``: N x 1 x H x W metres (0 = unfilled), or None without one."""
        if self.scaffold == "none":
            return None
        return scaffold_fill(batch["d"], self.scaffold, backend=self.fill_backend)

    def base(self, scaffold: torch.Tensor) -> torch.Tensor:
        """The scaffold (N x 1 x H x W metres) with its empty pixels at ``scaffold_floor``."""
        return torch.where(scaffold > 0, scaffold, torch.full_like(scaffold, self.scaffold_floor))

    def candidates(self, batch: Mapping[str, torch.Tensor], scaffold: torch.Tensor | None) -> torch.Tensor | None:
        """The select head's N x K x H x W candidate depths (metres), or None without that head."""
        if not self.select:
            return None
        if self.head == "lines":
            return line_candidates(batch["d"], self.base(scaffold))
        return local_candidates(batch["d"], self.base(scaffold))

    def raw_output(self, batch: Mapping[str, torch.Tensor], scaffold: torch.Tensor | None = None,
                   candidates: torch.Tensor | None = None) -> torch.Tensor:
        """Network output before scaling and clipping: N x C x H x W float32, metres / output_scale
        (with a scaffold: the log-depth correction r; with the select head C = K + 2: r, the gate and
        K logits). ``scaffold``: ``fill(batch)``, ``candidates``: ``candidates(batch, scaffold)``,
        computed if None."""
        inputs = self._inputs(batch)
        if self.scaffold != "none":
            scaffold = self.fill(inputs) if scaffold is None else scaffold
            channels = [inputs["d"].to(scaffold.dtype), scaffold]
            if self.select:
                candidates = self.candidates(inputs, scaffold) if candidates is None else candidates
                channels.append(candidates[:, 1:])
            inputs["d"] = torch.cat(channels, dim=1)
        height, width = next(iter(inputs.values())).shape[-2:]
        skips = {1: self._conv1(inputs)}
        x = skips[1] if self.maxpool is None else self.maxpool(skips[1])
        for k in range(2, min(self.pairs + 1, 5) + 1):
            x = getattr(self, f"conv{k}")(x)
            skips[k] = x
        if self.pairs == MAX_PAIRS:
            x = self.conv6(x)
        for k in range(self.pairs, 0, -1):
            x = self._decoder_step(k, x, skips)
        # The last conv in float32 even under --amp: its output is the depth (metres / output_scale) of
        # the paper's network, and bf16's 8 significant bits would round it to 20-40 cm steps beyond 25 m.
        with torch.autocast(x.device.type, enabled=False), _no_tf32(x):  # TF32 keeps 10 bits: as bad as bf16
            y = self.convtf(x.to(self.convtf[0].weight.dtype))
        # Cropped back by a negative pad rather than a slice: a new dense tensor, so that torch.export need not
        # decide whether the slice of the padded size is contiguous (which would fix the exported sizes).
        return F.pad(y, (0, width - y.shape[-1], 0, height - y.shape[-2]))

    def scale_output(self, raw: torch.Tensor, scaffold: torch.Tensor | None = None,
                     candidates: torch.Tensor | None = None) -> torch.Tensor:
        """raw (N x C x H x W) -> N x 1 x H x W metres: scale x raw in train mode, relu(scale x raw - tau)
        + tau in eval. With a scaffold (N x 1 x H x W metres): scaffold x exp(raw), or with the select
        head ``scaffold.select_depth`` of the ``candidates``; the same clip in eval."""
        if scaffold is None:
            depth = self.output_scale * raw.float()
        else:
            base = self.base(scaffold)
            if self.select:
                depth = select_depth(base, candidates, raw.float(), residual=self.head_residual)
            else:
                depth = apply_residual(base, raw.float())
            return depth if self.training else depth.clamp(min=self.min_depth)  # exact: the fill itself
        if self.training:
            return depth
        return F.relu(depth - self.min_depth) + self.min_depth

    def forward(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """batch: "d" N x 1 x H x W metres (0 = none) and/or "rgb" N x 3 x H x W / "g" N x 1 x H x W
        (0..255), as the modality needs. Returns N x 1 x H x W float32 depth in metres."""
        scaffold = self.fill(batch)
        candidates = self.candidates(batch, scaffold)
        return self.scale_output(self.raw_output(batch, scaffold, candidates), scaffold, candidates)
