"""Prediction on one's own files (``--predict``): pairing images with sparse depth by file name, the
intrinsics, and the writers (uint16 depth PNG, colour PNG, coloured PLY point cloud).
"""
from __future__ import annotations

import sys
from argparse import Namespace
from pathlib import Path

import numpy as np
import torch

import options
import visualize
from model import DepthCompletionNet
from wiring import InputError, amp_settings, check_keep_lidar, check_network_options, load_model, predict_batch

# ============================================================================ --predict

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


def list_files(path: Path | None, suffixes: tuple[str, ...], option: str) -> dict[str, Path]:
    """stem -> file: ``path`` itself, or the files of the folder ``path`` with these suffixes."""
    if path is None:
        return {}
    path = Path(path)
    if path.is_file():
        return {path.stem: path}
    if not path.is_dir():
        raise InputError(f"{option} {path}: no such file or folder")
    files = {p.stem: p for p in sorted(path.iterdir()) if p.suffix.lower() in suffixes and p.is_file()}
    if not files:
        raise InputError(f"{option} {path}: no {'/'.join(suffixes)} files in the folder")
    return files


def _kitti_partner_stem(stem: str) -> str:
    """KITTI val_selection_cropped names: <drive>_velodyne_raw_<frame>_image_02 -> <drive>_image_<frame>_image_02."""
    return stem.replace("_velodyne_raw_", "_image_")


def pair_predict_inputs(args: Namespace, modality: str) -> list[tuple[str, Path | None, Path | None]]:
    """(stem, rgb file or None, sparse file or None) per sample, paired by file stem."""
    rgbs = list_files(args.rgb, IMAGE_SUFFIXES, "--rgb")
    sparses = {_kitti_partner_stem(stem): path for stem, path in list_files(args.sparse, (".png",), "--sparse").items()}
    needs_image, needs_depth = modality != "d", modality.endswith("d")
    if needs_image and not rgbs:
        raise InputError(f"the checkpoint's network takes input {modality!r}: give --rgb")
    if needs_depth and not sparses:
        raise InputError(f"the checkpoint's network takes input {modality!r}: give --sparse (uint16 PNG)")
    if len(rgbs) == 1 and len(sparses) == 1:  # two single files pair whatever their names
        return [(next(iter(rgbs)), next(iter(rgbs.values())), next(iter(sparses.values())))]
    stems = sorted(rgbs) if rgbs else sorted(sparses)
    pairs = []
    for stem in stems:
        if rgbs and sparses and stem not in sparses:
            raise InputError(f"--rgb {rgbs[stem]} has no sparse depth with the same name in --sparse {args.sparse}")
        pairs.append((stem, rgbs.get(stem), sparses.get(stem)))
    if rgbs and sparses:  # a LiDAR frame without its image would be left out without a word
        for stem, path in sparses.items():
            if stem not in rgbs:
                raise InputError(f"--sparse {path} has no image with the same name in --rgb {args.rgb}")
    return pairs


def read_predict_intrinsics(path: Path | None, stem: str, camera: str, image: Path | None = None,
                            image_hw: tuple[int, int] | None = None) -> np.ndarray:
    """3 x 3 K: a 9-number file, a folder of ``<stem>.txt``, or a KITTI calib_cam_to_cam.txt. With ``image``
    and its ``image_hw``, a calib_cam_to_cam.txt is refused for an image of another size than its ``S_rect``
    (a val_selection crop: its K would be off by the crop)."""
    from dataloaders.calibration import image_size, read_intrinsics
    from dataloaders.depth_io import read_intrinsics_txt
    if path is None:  # run_predict skips the point cloud without --intrinsics
        raise InputError("--intrinsics is needed for the point cloud (a 9-number K file, a folder of "
                         "<name>.txt, or a KITTI calib_cam_to_cam.txt)")
    path = Path(path)
    if path.is_dir():
        path = path / f"{stem}.txt"
    if not path.is_file():
        raise InputError(f"--intrinsics: {path} not found")
    try:
        calibration = "P_rect_" in path.read_text()
        K = read_intrinsics(path, camera) if calibration else read_intrinsics_txt(path)
    except UnicodeDecodeError:
        raise InputError(f"--intrinsics {path}: not text (expected 9 numbers of K or a KITTI "
                         "calib_cam_to_cam.txt)") from None
    except (ValueError, OSError) as exc:  # the readers name the file
        raise InputError(f"--intrinsics: {exc}") from None
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"--intrinsics {path}: K must be finite with fx, fy > 0, got {np.asarray(K).tolist()}")
    if calibration and image_hw is not None:
        try:
            calib_hw = image_size(path, camera)
        except ValueError:  # no S_rect of this camera: nothing to compare
            return K
        if tuple(calib_hw) != tuple(image_hw):
            raise InputError(f"--intrinsics {path}: its {camera} image is {calib_hw[0]}x{calib_hw[1]} (S_rect), "
                             f"but {image} is {image_hw[0]}x{image_hw[1]} (HxW; a crop?): give the frame's own K "
                             "(a 9-number file, or a folder of <name>.txt as KITTI's val_selection_cropped/intrinsics)")
    return K


# What --predict reads besides the network options (checked against the checkpoint's network instead);
# every other option given with it (a dataset's, a training's, a loss's, an evaluation's) is refused.
PREDICT_USES = {"predict", "rgb", "sparse", "intrinsics", "camera", "out", "ply", "ply_max_depth", "color_bar",
                "keep_lidar", "vis_max_depth", "colormap", "cpu", "threads", "amp", "channels_last", "no_progress"}


def ignored_by_predict(explicit: set[str]) -> list[str]:
    """The options of ``explicit`` that --predict would not use, sorted."""
    network = options.option_groups()["model / ablation"] | {"input"}
    return sorted(explicit - PREDICT_USES - network)


def predict_sample(net: DepthCompletionNet, rgb: np.ndarray | None, sparse: np.ndarray | None,
                   device: torch.device, keep_lidar: bool = False, amp_dtype: torch.dtype | None = None,
                   channels_last: bool = False) -> np.ndarray:
    """rgb: H x W x 3 uint8, sparse: H x W metres (either may be None if unused). Returns H x W metres;
    ``keep_lidar``: the LiDAR's depth at its pixels (``scaffold.keep_lidar_depths``); ``amp_dtype`` /
    ``channels_last``: --amp / --channels-last (the network must already be channels-last for the latter)."""
    from dataloaders.transforms import rgb_to_grey
    batch = {}
    if rgb is not None:
        batch["rgb"] = torch.from_numpy(rgb.transpose(2, 0, 1).astype(np.float32))[None]
        batch["g"] = torch.from_numpy(np.asarray(rgb_to_grey(rgb), dtype=np.float32).reshape(1, *rgb.shape[:2]))[None]
    if sparse is not None:
        batch["d"] = torch.from_numpy(sparse.astype(np.float32))[None, None]
    return predict_batch(net, batch, device, amp_dtype=amp_dtype, channels_last=channels_last,
                         keep_lidar=keep_lidar).cpu().numpy()[0, 0]


def check_predict_inputs(args: Namespace, pairs: list[tuple[str, Path | None, Path | None]], out: Path
                         ) -> dict[str, np.ndarray | None]:
    """Read every input (image, sparse depth, K) and check that they agree and that --out is writable,
    so that a bad file stops --predict before anything is written: InputError naming the file.
    Returns {stem: its 3 x 3 K (None without --intrinsics)}."""
    from dataloaders.depth_io import read_depth_png, read_rgb
    from PIL import Image
    Ks = {}
    for stem, rgb_path, sparse_path in pairs:
        if rgb_path is not None:
            try:
                with Image.open(rgb_path) as image:
                    mode = image.mode
            except OSError:
                mode = None  # read_rgb below names the problem
            if mode is not None and mode.startswith("I"):
                raise InputError(f"--rgb {rgb_path}: a 16-bit single-channel PNG, a depth map rather than a camera "
                                 "image (depth goes to --sparse)")
        try:
            rgb = read_rgb(rgb_path) if rgb_path is not None else None
        except (ValueError, OSError) as exc:  # the readers name the file
            raise InputError(f"--rgb: {exc}") from None
        try:
            sparse = read_depth_png(sparse_path) if sparse_path is not None else None
        except (ValueError, OSError) as exc:
            raise InputError(f"--sparse: {exc}") from None
        if rgb is not None and sparse is not None and rgb.shape[:2] != sparse.shape:
            raise InputError(f"{rgb_path} is {rgb.shape[0]}x{rgb.shape[1]} but {sparse_path} is "
                             f"{sparse.shape[0]}x{sparse.shape[1]} (HxW): they must match")
        Ks[stem] = None if args.intrinsics is None else read_predict_intrinsics(
            args.intrinsics, stem, args.camera, rgb_path or sparse_path, (rgb if rgb is not None else sparse).shape[:2])
        if sparse is not None and not (sparse > 0).any():
            print(f"warning: {sparse_path} holds no LiDAR point: the depth there is the network's guess without "
                  "any measurement", file=sys.stderr, flush=True)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot create the folder ({exc.strerror or exc})") from None
    return Ks


def run_predict(args: Namespace, argv: list[str] | None = None) -> int:
    """Dense depth PNG, colourised PNG (with --color-bar: a labelled colour bar below it) and, with
    --intrinsics, a coloured PLY point cloud per input. ``argv``: the command line, to refuse the options
    that --predict would ignore (a network option that disagrees with the checkpoint, training and data options)."""
    from dataloaders.depth_io import read_depth_png, read_rgb, write_depth_png
    device = torch.device("cuda" if torch.cuda.is_available() and not args.cpu else "cpu")
    explicit = options.explicit_options(argv)
    ignored = ignored_by_predict(explicit)
    if ignored:
        names = ", ".join("--" + name.replace("_", "-") for name in ignored)
        raise InputError(f"{names}: not used by --predict (it reads --rgb / --sparse files, not a dataset, and "
                         "trains or scores nothing): omit it")
    net, _ = load_model(args.predict, device)
    check_network_options(args, explicit, net.to_config(), "--predict", args.predict)
    check_keep_lidar(args, net.modality)
    amp_dtype, _ = amp_settings(args.amp, device)
    if args.channels_last:
        net = net.to(memory_format=torch.channels_last)
    out = Path(args.out)
    pairs = pair_predict_inputs(args, net.modality)
    Ks = check_predict_inputs(args, pairs, out)  # every input before the first output
    if args.intrinsics is None:
        print("no --intrinsics: writing the depth PNGs only, no .ply point clouds (for those give a 9-number K "
              "file, a folder of <name>.txt or a KITTI calib_cam_to_cam.txt)", flush=True)
    for stem, rgb_path, sparse_path in pairs:
        rgb = read_rgb(rgb_path) if rgb_path is not None else None
        sparse = read_depth_png(sparse_path) if sparse_path is not None else None
        K = Ks[stem]
        depth = predict_sample(net, rgb, sparse if net.modality.endswith("d") else None, device, args.keep_lidar,
                               amp_dtype, args.channels_last)
        write_depth_png(out / f"{stem}_depth.png", depth)
        max_depth = args.vis_max_depth or _display_max_depth(depth, sparse)
        colour = visualize.colorize_depth(depth, max_depth, args.colormap)
        visualize.save_image(out / f"{stem}_depth_color.png",
                             visualize.with_color_bar(colour, max_depth, args.colormap) if args.color_bar else colour)
        scale = f"colour 0-{max_depth:.3g} m, near = {args.colormap}'s hot end"
        if K is None:
            print(f"{stem}: {out / (stem + '_depth.png')}, {stem}_depth_color.png ({scale})")
            continue
        points, used = visualize.backproject(depth, K, args.ply_max_depth)
        point_colours = (rgb if rgb is not None else colour)[used]
        visualize.write_ply(out / f"{stem}.ply", points, point_colours, binary=args.ply == "binary")
        print(f"{stem}: {out / (stem + '_depth.png')}, {stem}_depth_color.png ({scale}), {stem}.ply "
              f"({len(points)} points)")
    return 0


def _display_max_depth(depth: np.ndarray, sparse: np.ndarray | None) -> float:
    """Top of the colour scale: the LiDAR's largest depth, else the prediction's 99th percentile."""
    if sparse is not None and (sparse > 0).any():
        return float(sparse.max())
    return float(max(np.percentile(depth, 99), 1.0))


