"""Prediction on one's own files (``--predict``): pairing images with sparse depth by file name, the
intrinsics, the network of a checkpoint or a classical fill (``--method``), and the writers (uint16 depth
PNG, colour PNG, the mask of the rows the LiDAR covers, coloured PLY point cloud).
"""
from __future__ import annotations

import sys
from argparse import Namespace
from pathlib import Path

import numpy as np
import torch

import options
import visualize
from config_file import file_sha256
from dataloaders.point_clouds import (POINT_SUFFIXES, LidarProjection, is_point_cloud, lidar_projection,
                                      point_cloud_depth)
from model import DepthCompletionNet
from wiring import (InputError, amp_settings, check_keep_lidar, check_network_options, load_model, predict_batch,
                    wanted_cuda)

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
    files = {}
    for file in sorted(path.iterdir()):
        if file.suffix.lower() in suffixes and file.is_file():
            if file.stem in files:
                raise InputError(f"{option} {path}: {files[file.stem].name} and {file.name} are the same frame: "
                                 "keep one kind of file per frame")
            files[file.stem] = file
    if not files:
        raise InputError(f"{option} {path}: no {'/'.join(suffixes)} files in the folder")
    return files


def _kitti_partner_stem(stem: str) -> str:
    """KITTI val_selection_cropped names: <drive>_velodyne_raw_<frame>_image_02 -> <drive>_image_<frame>_image_02."""
    return stem.replace("_velodyne_raw_", "_image_")


def pair_predict_inputs(args: Namespace, modality: str, who: str | None = None
                        ) -> list[tuple[str, Path | None, Path | None]]:
    """(stem, rgb file or None, sparse file or None) per sample, paired by file stem. ``who``: what reads the
    inputs, for the message of a missing one (default: the checkpoint's network, which takes ``modality``)."""
    rgbs = list_files(args.rgb, IMAGE_SUFFIXES, "--rgb")
    sparses = {_kitti_partner_stem(stem): path
               for stem, path in list_files(args.sparse, (".png", *POINT_SUFFIXES), "--sparse").items()}
    needs_image, needs_depth = modality != "d", modality.endswith("d")
    who = who or f"the checkpoint's network takes input {modality!r}"
    if needs_image and not rgbs:
        raise InputError(f"{who}: give --rgb")
    if needs_depth and not sparses:
        raise InputError(f"{who}: give --sparse (uint16 depth PNGs, or .bin / .npy point clouds)")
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
PREDICT_USES = {"predict", "rgb", "sparse", "calib", "lidar_to_camera", "intrinsics", "camera", "out", "ply",
                "ply_max_depth", "color_bar",
                "keep_lidar", "vis_max_depth", "colormap", "cpu", "device", "threads", "amp", "channels_last", "no_progress",
                "method", "zero_above_lidar"}
# What only a network uses besides the network options: refused with --method nearest / ip_basic.
NETWORK_SPEED = {"amp", "channels_last"}


def ignored_by_predict(explicit: set[str], method: str = "network") -> list[str]:
    """The options of ``explicit`` that --predict (with ``method``) would not use, sorted."""
    network = options.option_groups()["model / ablation"] | {"input"}
    explicit = explicit - {"config", "config_sha256"}  # a recipe's own keys are in explicit, checked one by one
    if method != "network":  # a classical fill: no network to set up or speed up
        return sorted(explicit - (PREDICT_USES - NETWORK_SPEED))
    return sorted(explicit - PREDICT_USES - network)


def describe_checkpoint(path: Path, state: dict, config: dict) -> str:
    """One line: the checkpoint file, the first 12 hex digits of its SHA-256, its network (and the epoch
    its saved metrics come from, when it has them), e.g. ``checkpoint: best.pth (sha256 1a2b3c4d5e6f),
    ResNet-18, input d, width 16, scaffold ipbasic/select, epoch 4``."""
    network = f"ResNet-{config['layers']}, input {config['modality']}, width {config['width']}"
    scaffold = config.get("scaffold", "none")
    network += ", no scaffold" if scaffold == "none" else f", scaffold {scaffold}/{config.get('scaffold_head')}"
    metrics = state.get("metrics")
    if isinstance(metrics, dict) and isinstance(metrics.get("epoch"), int):
        network += f", epoch {metrics['epoch']}"
    return f"checkpoint: {path} (sha256 {file_sha256(path)[:12]}), {network}"


# --method nearest / ip_basic: evaluate.baseline_fill (the --baselines fills) and what it runs
CLASSICAL_METHODS = {"nearest": "nearest-neighbour fill of the LiDAR",
                     "ip_basic": "IP-Basic fast: 5 x 5 diamond dilation, extension to the top, Gaussian blur",
                     "scan_lines": "scan-line fill: see-through points dropped, lines joined, linear between lines"}


def classical_fill(sparse: np.ndarray, method: str, keep_lidar: bool = False) -> np.ndarray:
    """sparse: H x W metres (0 = no point) -> H x W metres, the fill ``method`` ("nearest" / "ip_basic")
    exactly as --evaluate --baselines scores it (``evaluate.baseline_fill``); ``keep_lidar``: the LiDAR's depth
    at its pixels (``scaffold.keep_lidar_depths``, as --baselines --keep-lidar's "ip_basic_kept")."""
    from evaluate import baseline_fill
    from scaffold import keep_lidar_depths
    d = torch.from_numpy(np.ascontiguousarray(sparse, dtype=np.float32))[None, None]
    fill = baseline_fill({"d": d}, method)
    if keep_lidar:
        fill = keep_lidar_depths(fill, d)
    return fill.numpy()[0, 0]


def lidar_rows(sparse: np.ndarray) -> np.ndarray:
    """The validity mask of ``<stem>_valid.png``: H x W bool, True on every pixel whose row is at or below
    the topmost image row holding at least one LiDAR point (depth > 0) of ``sparse`` (H x W metres), False
    on the rows above it (``criteria.rows_above_lidar``: there the depth is extrapolated upwards; 20-34 % of a
    KITTI frame). Whole rows only: it says nothing about holes between the LiDAR's rows or the columns beside
    it. All False for a frame without any point."""
    from criteria import rows_above_lidar
    d = torch.from_numpy(np.ascontiguousarray(sparse, dtype=np.float32))[None, None]
    return ~rows_above_lidar(d)[0, 0].numpy()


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


def predict_projection(args: Namespace, pairs: list[tuple[str, Path | None, Path | None]]
                       ) -> LidarProjection | None:
    """How the point clouds of --sparse land in the camera (--calib, or --lidar-to-camera with --intrinsics);
    None when --sparse holds depth PNGs only. InputError naming the option and the file."""
    clouds = [path for _, _, path in pairs if path is not None and is_point_cloud(path)]
    if not clouds:
        for name in ("calib", "lidar_to_camera"):
            if getattr(args, name) is not None:
                raise InputError(f"--{name.replace('_', '-')} {getattr(args, name)}: only used for point clouds "
                                 "(.bin / .npy) in --sparse, and it holds depth PNGs")
        return None
    if args.calib is not None:
        check_camera_folders(args.camera, [rgb for _, rgb, _ in pairs if rgb is not None] + clouds)
    try:
        return lidar_projection(args.calib, args.lidar_to_camera, args.intrinsics, args.camera)
    except (ValueError, OSError) as exc:  # the readers name the file
        raise InputError(f"--sparse {clouds[0]}: {exc}" if not str(exc).startswith("--") else str(exc)) from None


def check_camera_folders(camera: str, paths: list[Path]) -> None:
    """InputError when an input lies in another camera's folder than --camera (KITTI raw ``image_03/``, the
    object benchmark's ``image_3/``): its points would be projected into the wrong camera, ~0.5 m aside."""
    import re
    wanted = camera.replace("image_", "").lstrip("0") or "0"
    for path in paths:
        for part in Path(path).parts[:-1]:
            match = re.fullmatch(r"image_0?([0-3])", part)
            if match and match.group(1) != wanted:
                raise InputError(f"{path} lies in a folder of camera {part} but --camera is {camera}: give "
                                 f"--camera image_0{match.group(1)} (the calibration's matrices of that camera)")


def read_sparse(path: Path, projection: LidarProjection | None, image_hw: tuple[int, int] | None) -> np.ndarray:
    """H x W metres (0 = no point) of a --sparse file: a depth PNG, or a point cloud projected with
    ``projection`` into an ``image_hw`` image (the image's size, else the calibration's)."""
    from dataloaders.depth_io import read_depth_png
    if not is_point_cloud(path):
        return read_depth_png(path)
    size = image_hw or projection.image_hw
    if size is None:
        raise ValueError(f"{path}: a point cloud needs the image's size: give --rgb (or --calib DATE_DIR, whose "
                         "S_rect says it)")
    if image_hw is not None and projection.image_hw is not None and tuple(image_hw) != tuple(projection.image_hw):
        raise ValueError(f"{path}: the image is {image_hw[0]}x{image_hw[1]} but {projection.source} is for "
                         f"{projection.image_hw[0]}x{projection.image_hw[1]} (a crop? give the frame's own calibration)")
    return point_cloud_depth(path, projection, size)


def check_predict_inputs(args: Namespace, pairs: list[tuple[str, Path | None, Path | None]], out: Path,
                         projection: LidarProjection | None = None) -> dict[str, np.ndarray | None]:
    """Read every input (image, sparse depth or point cloud, K) and check that they agree and that --out is
    writable, so that a bad file stops --predict before anything is written: InputError naming the file.
    Returns {stem: its 3 x 3 K (--intrinsics, else the point clouds' calibration; None without either)}."""
    from dataloaders.depth_io import read_rgb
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
            sparse = read_sparse(sparse_path, projection, rgb.shape[:2] if rgb is not None else None) \
                if sparse_path is not None else None
        except (ValueError, OSError) as exc:
            raise InputError(f"--sparse: {exc}") from None
        if rgb is not None and sparse is not None and rgb.shape[:2] != sparse.shape:
            raise InputError(f"{rgb_path} is {rgb.shape[0]}x{rgb.shape[1]} but {sparse_path} is "
                             f"{sparse.shape[0]}x{sparse.shape[1]} (HxW): they must match")
        if args.intrinsics is not None:
            Ks[stem] = read_predict_intrinsics(args.intrinsics, stem, args.camera, rgb_path or sparse_path,
                                               (rgb if rgb is not None else sparse).shape[:2])
        else:
            Ks[stem] = projection.K if projection is not None and is_point_cloud(sparse_path) else None
        if sparse is not None and not (sparse > 0).any():
            guess = ("the depth there is the network's guess without any measurement" if args.method == "network"
                     else f"--method {args.method} leaves its depth 0 (nothing to fill from)")
            print(f"warning: {sparse_path} holds no LiDAR point: {guess}", file=sys.stderr, flush=True)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot create the folder ({exc.strerror or exc})") from None
    return Ks


def run_predict(args: Namespace, argv: list[str] | None = None) -> int:
    """Per input ``<stem>``, in --out: the dense depth ``<stem>_depth.png`` (uint16, metres x 256), its colours
    ``<stem>_depth_color.png`` (with --color-bar: a labelled colour bar below it), with --sparse the mask
    ``<stem>_valid.png`` (``lidar_rows``: 255 on the rows at or below the topmost LiDAR row, 0 above it; with
    --zero-above-lidar the depth there is 0 and has no points) and, with --intrinsics, a coloured PLY point
    cloud ``<stem>.ply``. The depth is the checkpoint's network (--method network) or a classical fill of
    --sparse (--method nearest / ip_basic: no checkpoint; --rgb only colours the point cloud). ``argv``: the
    command line, to refuse the options that --predict would ignore (a network option that disagrees with the
    checkpoint, training and data options; with a classical fill, every network option)."""
    from dataloaders.depth_io import read_rgb
    explicit = options.explicit_options(argv)
    ignored = ignored_by_predict(explicit, args.method)
    if ignored:
        names = ", ".join("--" + name.replace("_", "-") for name in ignored)
        if args.method != "network":
            raise InputError(f"{names}: not used by --predict --method {args.method} (a classical fill of the "
                             "LiDAR, no network): omit it")
        raise InputError(f"{names}: not used by --predict (it reads --rgb / --sparse files, not a dataset, and "
                         "trains or scores nothing): omit it")
    if args.method == "network":
        device = torch.device("cuda" if wanted_cuda(args) else "cpu")
        net, state = load_model(args.predict, device)
        check_network_options(args, explicit, net.to_config(), "--predict", args.predict)
        check_keep_lidar(args, net.modality)
        amp_dtype, _ = amp_settings(args.amp, device)
        if args.channels_last:
            net = net.to(memory_format=torch.channels_last)
        pairs = pair_predict_inputs(args, net.modality)
        uses_depth = net.modality.endswith("d")
        described = describe_checkpoint(Path(args.predict), state, net.to_config())

        def complete(rgb, sparse):
            return predict_sample(net, rgb, sparse if uses_depth else None, device, args.keep_lidar, amp_dtype,
                                  args.channels_last)
    else:
        pairs = pair_predict_inputs(args, "d", f"--method {args.method} fills the LiDAR")
        described = f"method: {args.method} ({CLASSICAL_METHODS[args.method]}; as --baselines), no network or checkpoint"

        def complete(rgb, sparse):
            return classical_fill(sparse, args.method, args.keep_lidar)
    if args.zero_above_lidar and any(sparse_path is None for _, _, sparse_path in pairs):
        raise InputError("--zero-above-lidar zeroes the rows above the topmost LiDAR row: give --sparse")
    out = Path(args.out)
    projection = predict_projection(args, pairs)
    Ks = check_predict_inputs(args, pairs, out, projection)  # every input before the first output
    print(described, flush=True)
    if projection is not None:
        print(f"point clouds projected with {projection.source}", flush=True)
    without_k = [stem for stem, K in Ks.items() if K is None]
    if without_k:
        which = "" if len(without_k) == len(Ks) else f" for {len(without_k)} of {len(Ks)} inputs (the depth PNGs)"
        print(f"no --intrinsics: writing the depth PNGs only, no .ply point clouds{which} (for those give a "
              "9-number K file, a folder of <name>.txt or a KITTI calib_cam_to_cam.txt)", flush=True)
    for stem, rgb_path, sparse_path in pairs:
        rgb = read_rgb(rgb_path) if rgb_path is not None else None
        sparse = read_sparse(sparse_path, projection, rgb.shape[:2] if rgb is not None else None) \
            if sparse_path is not None else None
        K = Ks[stem]
        depth = complete(rgb, sparse)
        written = [str(out / f"{stem}_depth.png"), f"{stem}_depth_color.png"]
        valid = lidar_rows(sparse) if sparse is not None else None
        if valid is not None and args.zero_above_lidar:
            depth = np.where(valid, depth, 0.0).astype(np.float32)
        visualize.save_depth_png(out / f"{stem}_depth.png", depth)
        max_depth = args.vis_max_depth or _display_max_depth(depth, sparse)
        colour = visualize.colorize_depth(depth, max_depth, args.colormap)
        visualize.save_image(out / f"{stem}_depth_color.png",
                             visualize.with_color_bar(colour, max_depth, args.colormap) if args.color_bar else colour)
        scale = f"colour 0-{max_depth:.3g} m, near = {args.colormap}'s hot end"
        written[-1] += f" ({scale})"
        if valid is not None:
            visualize.save_mask(out / f"{stem}_valid.png", valid)
            above = 100.0 * (1.0 - valid.mean())
            written.append(f"{stem}_valid.png ({above:.1f} % above the LiDAR{', depth 0' if args.zero_above_lidar else ''})")
        if K is not None:
            points, used = visualize.backproject(depth, K, args.ply_max_depth)
            point_colours = (rgb if rgb is not None else colour)[used]
            visualize.write_ply(out / f"{stem}.ply", points, point_colours, binary=args.ply == "binary")
            written.append(f"{stem}.ply ({len(points)} points)")
        print(f"{stem}: " + ", ".join(written))
    return 0


def _display_max_depth(depth: np.ndarray, sparse: np.ndarray | None) -> float:
    """Top of the colour scale: the LiDAR's largest depth, else the prediction's 99th percentile."""
    if sparse is not None and (sparse > 0).any():
        return float(sparse.max())
    return float(max(np.percentile(depth, 99), 1.0))


