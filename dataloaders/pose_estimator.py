"""Relative pose between the current and a nearby frame by feature matching + PnP (the paper's EPnP + RANSAC).

Pipeline (``PoseEstimator.estimate``):
  1. SIFT (default; Lowe's ratio test) or ORB (faster; Hamming distance + ratio test) keypoints and
     matches between the current and the nearby grey image.
  2. Each current keypoint looks up a depth in the sparse LiDAR map. LiDAR is too sparse for a keypoint
     to sit on a measured pixel, so the depth is spread over a 4 x 4 window as in the reference
     implementation, but with the **nearest valid** depth of the window rather than the largest value
     (grey dilation = max): at a depth edge the max would attach background depth to foreground
     keypoints, and the Velodyne, mounted above the camera, already lets background points show
     through next to foreground objects. Keypoints whose window mixes depths (max / min - 1 above
     ``max_depth_spread``) are dropped, as their depth is ambiguous.
  3. Back-projection with the pixel-centre convention: ``X = z K^-1 (u, v, 1)`` at the keypoint's
     sub-pixel position.
  4. ``cv2.solvePnPRansac`` (EPnP minimal solver, reprojection threshold ``ransac_px``, confidence 0.99),
     then Levenberg-Marquardt refinement on the inliers.
  5. Failure checks: too few matches / inliers, or implausible motion (|t| > ``max_translation`` m or
     rotation > ``max_rotation_deg``). On failure ``T`` is the identity and ``success`` is False.

The result is ``T_{cur->near}``: ``X_near = R X_cur + t`` (docs/conventions.md).

Poses are computed on the **uncropped, unflipped** images with the full-image K. A crop only changes K
(``cx -= left``, ``cy -= top``), not the pose; a horizontal flip mirrors the pose, ``T' = F T F`` with
``F = diag(-1, 1, 1, 1)`` (``inverse_warp.flip_pose``). So one cached pose per frame pair serves every
augmentation.

Per-frame reuse: ``estimate`` is ``frame_features`` of each image (detection; for the current frame
also the keypoints' depth lookup, which needs only its own LiDAR) followed by ``estimate_from_features``
(matching, PnP, checks). A precompute that detects each frame once and reuses its ``FrameFeatures`` for
all of its pairs (``dataloaders/pose_table.py``) therefore gets exactly the per-pair poses.
"""
from __future__ import annotations

import json
import os
import re
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from dataloaders.depth_io import create_temp_beside

METHODS = ("sift", "orb")
SETTING_NAMES = ("method", "ratio", "min_inliers", "min_matches", "ransac_px", "max_translation", "max_rotation_deg",
                 "n_features", "depth_kernel", "max_depth_spread", "ransac_iterations", "confidence", "refine")
_SAFE_KEY = re.compile(r"^[A-Za-z0-9._-]+$")


@dataclass
class PoseResult:
    """Outcome of one PnP estimate.

    Attributes:
        T: 4 x 4 float64 ``T_{cur->near}`` (metres); identity when ``success`` is False.
        success: the estimate passed every check.
        n_matches: feature matches that survived the ratio test and found a depth.
        n_inliers: RANSAC inliers (0 if PnP did not run).
        reason: "ok" or why the estimate was rejected.
    """
    T: np.ndarray = field(default_factory=lambda: np.eye(4))
    success: bool = False
    n_matches: int = 0
    n_inliers: int = 0
    reason: str = ""


@dataclass
class FrameFeatures:
    """Keypoints of one image (``PoseEstimator.frame_features``), reusable for all of its pairs.

    Attributes:
        pixels: n x 2 float64 keypoint positions (u, v; pixel-centre convention).
        descriptors: n x D descriptors (None when nothing was detected).
        image_hw: (H, W) of the image.
        K: 3 x 3 intrinsics, points, lifted_descriptors: only for a current frame (given its depth):
            the keypoints that found a LiDAR depth as N x 3 camera points (metres) and their N x D
            descriptors; None for a frame used only as a nearby frame.
    """
    pixels: np.ndarray
    descriptors: np.ndarray | None
    image_hw: tuple[int, int]
    K: np.ndarray | None = None
    points: np.ndarray | None = None
    lifted_descriptors: np.ndarray | None = None


def _checked_depth(depth: np.ndarray, K: np.ndarray, image_hw: tuple[int, int], depth_name: str,
                   image_name: str) -> np.ndarray:
    """``depth`` as float32 after checking it matches the image size and that K is 3 x 3."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape != tuple(image_hw):
        raise ValueError(f"{depth_name} is {depth.shape}, {image_name} is {tuple(image_hw)}: sizes must match")
    if np.asarray(K).shape != (3, 3):
        raise ValueError(f"K must be 3 x 3, got shape {np.asarray(K).shape}")
    return depth


def failed_result(reason: str, n_matches: int = 0, n_inliers: int = 0) -> PoseResult:
    """A failed ``PoseResult`` (identity pose)."""
    return PoseResult(T=np.eye(4), success=False, n_matches=n_matches, n_inliers=n_inliers, reason=reason)


def relative_pose_from_absolute(T_wc_cur: np.ndarray, T_wc_near: np.ndarray) -> np.ndarray:
    """``T_{cur->near} = inv(T_wc_near) @ T_wc_cur`` from two 4 x 4 camera-to-world poses (metres)."""
    return np.linalg.inv(np.asarray(T_wc_near, dtype=np.float64)) @ np.asarray(T_wc_cur, dtype=np.float64)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (degrees) of a 3 x 3 rotation matrix."""
    cos_angle = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos_angle)))


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float, float]:
    """Errors of a 4 x 4 relative pose estimate.

    Returns:
        (rot_err_deg: angle of ``R_est^T R_true``, trans_err_m: ``|t_est - t_true|`` in metres,
        trans_err_rel: ``trans_err_m / |t_true|``, NaN when the true translation is zero).
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    T_true = np.asarray(T_true, dtype=np.float64)
    rot_err = rotation_angle_deg(T_est[:3, :3].T @ T_true[:3, :3])
    trans_err = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    true_norm = float(np.linalg.norm(T_true[:3, 3]))
    return rot_err, trans_err, trans_err / true_norm if true_norm > 0 else float("nan")


def nearest_depth_window(depth: np.ndarray, kernel_size: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest valid depth in a ``kernel_size`` square window around each pixel.

    Args:
        depth: H x W float metres, 0 = no measurement.
    Returns:
        (nearest, farthest): H x W float32 metres, 0 where the window holds no measurement.
        For an even size the window spans ``-k/2 .. k/2 - 1`` (OpenCV's default anchor).
    """
    depth = np.asarray(depth, dtype=np.float32)
    kernel = np.ones((kernel_size, kernel_size), np.uint8)
    valid = depth > 0
    nearest = cv2.erode(np.where(valid, depth, np.inf).astype(np.float32), kernel,
                        borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    nearest[~np.isfinite(nearest)] = 0.0
    farthest = cv2.dilate(np.where(valid, depth, 0).astype(np.float32), kernel,
                          borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return nearest, farthest


def backproject(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """N x 2 pixels (u, v; pixel-centre convention) and N depths (metres) -> N x 3 camera points (metres)."""
    K = np.asarray(K, dtype=np.float64)
    x = (pixels[:, 0] - K[0, 2]) / K[0, 0]
    y = (pixels[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], axis=1)


def pose_from_rvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """4 x 4 transform from an OpenCV rotation vector and translation."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def to_grey(rgb: np.ndarray, name: str) -> np.ndarray:
    """H x W x 3 uint8 RGB -> H x W uint8 luma (ITU-R 601)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{name} must be H x W x 3 (RGB), got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


class PoseEstimator:
    """``T_{cur->near}`` from an RGB pair and the current frame's sparse depth (see module docstring).

    The OpenCV detector and matcher are created lazily in each process (DataLoader workers fork or
    spawn; OpenCV objects are neither picklable nor safe to share), so an estimator can be built in the
    main process and handed to workers.
    """

    def __init__(self, method: str = "sift", ratio: float = 0.8, min_inliers: int = 12,
                 ransac_px: float = 2.0, max_translation: float = 5.0, max_rotation_deg: float = 20.0,
                 n_features: int = 0, min_matches: int | None = None, depth_kernel: int = 4,
                 max_depth_spread: float | None = 0.1, ransac_iterations: int = 1000,
                 confidence: float = 0.99, refine: bool = True):
        """
        Args:
            method: "sift" or "orb".
            ratio: Lowe's ratio-test threshold (best / second-best descriptor distance).
            min_inliers: fewer RANSAC inliers -> failure. 12 still accepts offset-3 pairs of small
                (188 x 621) synthetic frames (median 32 inliers there, ~200-500 on real KITTI), while
                unrelated image pairs reach no RANSAC consensus at all (<= 1 inlier) in our checks.
            ransac_px: RANSAC reprojection error threshold, pixels.
            max_translation: larger |t| (metres) -> failure (implausible between nearby frames).
            max_rotation_deg: larger rotation angle (degrees) -> failure.
            n_features: keypoints kept per image (0: all for SIFT, 5000 for ORB).
            min_matches: fewer depth-carrying matches -> failure without running PnP (default min_inliers).
            depth_kernel: side of the window a keypoint searches for a LiDAR depth, pixels.
            max_depth_spread: drop keypoints whose window's (max / min - 1) exceeds this; None keeps all.
            ransac_iterations, confidence: RANSAC settings.
            refine: Levenberg-Marquardt refinement on the inliers after RANSAC.
        """
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {ratio}")
        if min_inliers < 4:
            raise ValueError(f"min_inliers must be >= 4 (PnP needs 4 points), got {min_inliers}")
        if depth_kernel < 1:
            raise ValueError(f"depth_kernel must be >= 1, got {depth_kernel}")
        self.method = method
        self.ratio = ratio
        self.min_inliers = min_inliers
        self.min_matches = min_inliers if min_matches is None else max(min_matches, 4)
        self.ransac_px = ransac_px
        self.max_translation = max_translation
        self.max_rotation_deg = max_rotation_deg
        self.n_features = n_features
        self.depth_kernel = depth_kernel
        self.max_depth_spread = max_depth_spread
        self.ransac_iterations = ransac_iterations
        self.confidence = confidence
        self.refine = refine
        self._cv_objects = None  # (pid, detector, matcher), created on first use in each process

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_cv_objects"] = None
        return state

    def settings(self) -> dict:
        """Every option that changes a pose (JSON-able): a pose table records it, and a loader only
        reads a table whose settings equal its estimator's."""
        return {name: getattr(self, name) for name in SETTING_NAMES}

    def _detector_and_matcher(self):
        pid = os.getpid()
        if self._cv_objects is None or self._cv_objects[0] != pid:
            if self.method == "sift":
                detector = cv2.SIFT_create(nfeatures=self.n_features)
                matcher = cv2.BFMatcher(cv2.NORM_L2)
            else:
                detector = cv2.ORB_create(nfeatures=self.n_features or 5000)
                matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
            self._cv_objects = (pid, detector, matcher)
        return self._cv_objects[1], self._cv_objects[2]

    def detect(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Keypoints of an H x W uint8 image.

        Returns:
            (n_kp x 2 float64 positions (u, v), pixel-centre convention; n_kp x D descriptors or None).
        """
        detector, _ = self._detector_and_matcher()
        keypoints, descriptors = detector.detectAndCompute(grey, None)
        pixels = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(-1, 2)
        return pixels, descriptors

    def match(self, desc_cur: np.ndarray | None, desc_near: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Ratio-test matches of current descriptors (Q x D) against nearby ones (T x D).

        Returns:
            (index_cur, index_near): M int arrays, each nearby keypoint used at most once.
        """
        empty = np.zeros(0, np.int64)
        if desc_cur is None or desc_near is None or len(desc_cur) < 1 or len(desc_near) < 2:
            return empty, empty
        _, matcher = self._detector_and_matcher()
        pairs = matcher.knnMatch(desc_cur, desc_near, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < self.ratio * p[1].distance]
        good = self._unique_targets(good)
        return (np.array([m.queryIdx for m in good], np.int64).reshape(-1),
                np.array([m.trainIdx for m in good], np.int64).reshape(-1))

    @staticmethod
    def _unique_targets(matches: list) -> list:
        """Keep, for each nearby keypoint, only its best match (several current keypoints may pick it)."""
        best: dict[int, object] = {}
        for m in matches:
            if m.trainIdx not in best or m.distance < best[m.trainIdx].distance:
                best[m.trainIdx] = m
        return list(best.values())

    def lift_to_3d(self, pixels_cur: np.ndarray, depth_cur: np.ndarray,
                   K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """3D points (current camera frame) of the keypoints that find a depth.

        Args:
            pixels_cur: M x 2 (u, v) keypoints of the current image.
            depth_cur: H x W float metres, 0 = none.
            K: 3 x 3 intrinsics of the current image.
        Returns:
            (points N x 3 metres, keep: M bool, which keypoints were lifted).
        """
        nearest, farthest = nearest_depth_window(depth_cur, self.depth_kernel)
        height, width = depth_cur.shape
        cols = np.clip(np.floor(pixels_cur[:, 0] + 0.5).astype(np.int64), 0, width - 1)
        rows = np.clip(np.floor(pixels_cur[:, 1] + 0.5).astype(np.int64), 0, height - 1)
        z_near, z_far = nearest[rows, cols], farthest[rows, cols]
        keep = z_near > 0
        if self.max_depth_spread is not None:
            keep &= z_far <= z_near * (1.0 + self.max_depth_spread)
        return backproject(pixels_cur[keep], z_near[keep].astype(np.float64), K), keep

    def solve_pnp(self, points: np.ndarray, pixels_near: np.ndarray,
                  K: np.ndarray) -> tuple[np.ndarray | None, int]:
        """EPnP + RANSAC (+ LM refinement) of N x 3 current-frame points seen at N x 2 nearby pixels.

        Returns:
            (4 x 4 ``T_{cur->near}`` or None if RANSAC failed, number of inliers).
        """
        K = np.asarray(K, dtype=np.float64)
        try:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                points, pixels_near, K, None, iterationsCount=self.ransac_iterations,
                reprojectionError=self.ransac_px, confidence=self.confidence, flags=cv2.SOLVEPNP_EPNP)
        except cv2.error:  # degenerate point sets (e.g. all collinear) make OpenCV throw
            return None, 0
        if not ok or inliers is None or len(inliers) < 4:
            return None, 0 if inliers is None else len(inliers)
        inliers = inliers.reshape(-1)
        if self.refine:
            rvec, tvec = cv2.solvePnPRefineLM(points[inliers], pixels_near[inliers], K, None, rvec, tvec)
            projected = cv2.projectPoints(points, rvec, tvec, K, None)[0].reshape(-1, 2)
            in_front = (points @ cv2.Rodrigues(rvec)[0].T + tvec.reshape(1, 3))[:, 2] > 0
            residual = np.linalg.norm(projected - pixels_near, axis=1)
            inliers = np.flatnonzero(in_front & (residual < self.ransac_px))
            if len(inliers) >= 4:
                rvec, tvec = cv2.solvePnPRefineLM(points[inliers], pixels_near[inliers], K, None, rvec, tvec)
        return pose_from_rvec(rvec, tvec), len(inliers)

    def check_motion(self, T: np.ndarray) -> str:
        """"ok", or why a 4 x 4 relative pose is implausible between nearby frames."""
        translation = float(np.linalg.norm(T[:3, 3]))
        rotation = rotation_angle_deg(T[:3, :3])
        if not np.all(np.isfinite(T)):
            return "non-finite pose"
        if translation > self.max_translation:
            return f"implausible translation {translation:.2f} m > {self.max_translation} m"
        if rotation > self.max_rotation_deg:
            return f"implausible rotation {rotation:.1f} deg > {self.max_rotation_deg} deg"
        return "ok"

    def estimate(self, rgb_cur: np.ndarray, depth_cur: np.ndarray, rgb_near: np.ndarray,
                 K: np.ndarray) -> PoseResult:
        """Relative pose ``T_{cur->near}``.

        Args:
            rgb_cur, rgb_near: H x W x 3 uint8 RGB (uncropped, unflipped).
            depth_cur: H x W float32 metres of the current frame, 0 = none.
            K: 3 x 3 intrinsics of both images (pixel-centre convention).
        Returns:
            PoseResult; identity pose and ``success=False`` when any check fails.
        """
        grey_cur, grey_near = to_grey(rgb_cur, "rgb_cur"), to_grey(rgb_near, "rgb_near")
        cur = self._grey_features(grey_cur, depth_cur, K, "depth_cur", "rgb_cur")
        return self.estimate_from_features(cur, self._grey_features(grey_near))

    def frame_features(self, rgb: np.ndarray, depth: np.ndarray | None = None, K: np.ndarray | None = None,
                       name: str = "rgb") -> FrameFeatures:
        """Keypoints of one image, detected once and reusable for every pair the frame belongs to.

        Args:
            rgb: H x W x 3 uint8 RGB (uncropped, unflipped).
            depth, K: the frame's H x W sparse depth (metres, 0 = none) and 3 x 3 intrinsics when it
                is the *current* frame of a pair (its keypoints are then lifted to 3D); None for a
                frame used only as a nearby frame.
        Returns:
            FrameFeatures; ``estimate_from_features(cur, near)`` then equals ``estimate`` on the images.
        """
        if (depth is None) != (K is None):
            raise ValueError("frame_features: give both depth and K (a current frame) or neither (a nearby frame)")
        return self._grey_features(to_grey(rgb, name), depth, K, f"depth of {name}", name)

    def _grey_features(self, grey: np.ndarray, depth: np.ndarray | None = None, K: np.ndarray | None = None,
                       depth_name: str = "depth", image_name: str = "rgb") -> FrameFeatures:
        """``frame_features`` of an H x W uint8 grey image (inputs checked before any detection)."""
        if depth is not None:
            depth = _checked_depth(depth, K, tuple(grey.shape), depth_name, image_name)
        pixels, descriptors = self.detect(grey)
        features = FrameFeatures(pixels=pixels, descriptors=descriptors, image_hw=tuple(grey.shape))
        return features if depth is None else self._lift(features, depth, K)

    def lift_features(self, features: FrameFeatures, depth: np.ndarray, K: np.ndarray,
                      name: str = "rgb") -> FrameFeatures:
        """The features of a frame detected as a nearby frame, made those of a current frame (its
        keypoints lifted with its H x W depth and 3 x 3 K) without detecting them again."""
        depth = _checked_depth(depth, K, tuple(features.image_hw), f"depth of {name}", name)
        return self._lift(features, depth, K)

    def _lift(self, features: FrameFeatures, depth: np.ndarray, K: np.ndarray) -> FrameFeatures:
        # only keypoints with a depth can enter PnP: matching just those cuts the matching time ~3x
        K = np.asarray(K, dtype=np.float64)
        points, keep = self.lift_to_3d(features.pixels, depth, K)
        lifted = None if features.descriptors is None else features.descriptors[keep]
        return replace(features, K=K, points=points, lifted_descriptors=lifted)

    def estimate_from_features(self, cur: FrameFeatures, near: FrameFeatures) -> PoseResult:
        """``T_{cur->near}`` from the features of the current frame (with depth and K) and of the nearby one.

        The same computation as ``estimate`` (which calls this), so a frame's features detected once
        give, for each of its pairs, exactly the pose of the per-pair path.
        """
        if cur.points is None:
            raise ValueError("estimate_from_features: the current frame's features need its depth and K "
                             "(frame_features(rgb, depth, K))")
        K = cur.K
        index_cur, index_near = self.match(cur.lifted_descriptors, near.descriptors)
        points, pixels_near = cur.points[index_cur], near.pixels[index_near]
        n_matches = len(points)
        if n_matches < self.min_matches:
            return failed_result(f"too few matches with depth ({n_matches} < {self.min_matches})", n_matches)
        T, n_inliers = self.solve_pnp(points, pixels_near, K)
        if T is None:
            return failed_result("PnP RANSAC failed", n_matches, n_inliers)
        if n_inliers < self.min_inliers:
            return failed_result(f"too few inliers ({n_inliers} < {self.min_inliers})", n_matches, n_inliers)
        reason = self.check_motion(T)
        if reason != "ok":
            return failed_result(reason, n_matches, n_inliers)
        return PoseResult(T=T, success=True, n_matches=n_matches, n_inliers=n_inliers, reason="ok")


class PoseCache:
    """Persistent cache: one small file per (key) pair, atomic writes (temp + os.replace), safe with many
    DataLoader workers.

    Each entry is ``<cache_dir>/<key>.json``. A writer fills a private temporary file in the same folder
    and renames it over the entry, so a reader sees either nothing or a complete entry; two workers
    writing the same key both write valid files and the last rename wins. An unreadable entry (e.g.
    left by a full disk) is reported with a warning and treated as missing, so it gets recomputed.
    """

    def __init__(self, cache_dir: str | os.PathLike):
        self.cache_dir = Path(cache_dir)
        self.cache_dir.mkdir(parents=True, exist_ok=True)

    @staticmethod
    def make_key(drive: str, camera: str, frame: int | str, near_frame: int | str, method: str) -> str:
        """File-name-safe key, e.g. ``2011_09_26_drive_0001_sync__image_02__0000000005__0000000006__sift``."""
        fmt = lambda f: f"{f:010d}" if isinstance(f, (int, np.integer)) else str(f)
        key = "__".join([str(drive), str(camera), fmt(frame), fmt(near_frame), str(method)])
        if not _SAFE_KEY.match(key):
            raise ValueError(f"pose cache key parts may only use letters, digits, '.', '_' and '-': {key!r}")
        return key

    def _path(self, key: str) -> Path:
        if not _SAFE_KEY.match(key):
            raise ValueError(f"invalid pose cache key {key!r} (use PoseCache.make_key)")
        return self.cache_dir / f"{key}.json"

    n_nonfinite = 0  # entries with a non-finite pose that get() met in this process (each recomputed)

    def get(self, key: str) -> PoseResult | None:
        """The cached result for ``key``, or None when absent, unreadable or non-finite (then recomputed)."""
        path = self._path(key)
        try:
            entry = json.loads(path.read_text())
            T = np.array(entry["T"], dtype=np.float64).reshape(4, 4)
            if not np.all(np.isfinite(T)):  # a NaN pose would silently void the photometric loss
                self.n_nonfinite += 1
                warnings.warn(f"pose cache entry {path} holds a non-finite pose: recomputing it "
                              f"({self.n_nonfinite} such entries in this process)")
                return None
            return PoseResult(T=T, success=bool(entry["success"]), n_matches=int(entry["n_matches"]),
                              n_inliers=int(entry["n_inliers"]), reason=str(entry["reason"]))
        except FileNotFoundError:
            return None
        except (ValueError, KeyError, TypeError) as exc:
            warnings.warn(f"ignoring unreadable pose cache entry {path}: {exc}")
            return None

    def put(self, key: str, result: PoseResult) -> None:
        """Store ``result`` under ``key`` atomically."""
        path = self._path(key)
        entry = {"T": np.asarray(result.T, dtype=np.float64).reshape(16).tolist(),
                 "success": bool(result.success), "n_matches": int(result.n_matches),
                 "n_inliers": int(result.n_inliers), "reason": str(result.reason)}
        fd, tmp_name = create_temp_beside(path)
        try:
            with os.fdopen(fd, "w") as handle:
                json.dump(entry, handle)
            os.replace(tmp_name, path)
        except BaseException:
            if os.path.exists(tmp_name):
                os.unlink(tmp_name)
            raise
