"""Segmentation datasets: loading (DRIVE, simulated exports, any image/mask folder pair), input normalisation and
the vessel-biased patch sampler.

This module reads files (it is offline tooling for ``safear seg``, like ``pipeline/sim/export.py`` writes them); the
arrays it returns are what the rest of ``pipeline/seg`` and the live segmenter work on:

- ``image``: (H, W, 3) uint8 **BGR** (OpenCV order, as everywhere in SafeAR);
- ``mask``:  (H, W) bool, vessel pixels;
- ``fov``:   (H, W) bool, pixels that count in metrics and training (all True where a data set has no FOV mask).

Normalisation (``normalise``) is the single place that turns a BGR image into the network input; the checkpoint
records its name so inference uses the one the network was trained with.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal, Sequence

import cv2
import numpy as np

Normalisation = Literal["bgr_standardise", "green_clahe"]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".gif", ".bmp", ".ppm")


@dataclass
class Sample:
    """One annotated image."""

    name: str
    image: np.ndarray
    """(H, W, 3) uint8 BGR."""
    mask: np.ndarray
    """(H, W) bool, vessel."""
    fov: np.ndarray
    """(H, W) bool, evaluated / trained pixels."""
    group: str = ""
    """Fold label (the simulated "video" a frame comes from); "" when the data set has none."""


# ------------------------------------------------------------------------------------------------ reading files
def read_image(path: Path) -> np.ndarray:
    """Read a colour image (PNG/JPEG/TIFF/GIF...) as (H, W, 3) uint8 BGR."""
    path = Path(path)
    img = None
    if path.suffix.lower() not in (".gif", ".tif", ".tiff"):
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        img = _read_pil(path)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        img = np.ascontiguousarray(img[..., :3][..., ::-1])  # RGB -> BGR
    if img.dtype != np.uint8:
        img = _to_uint8(img)
    return img


def read_mask(path: Path) -> np.ndarray:
    """Read a binary mask (any non-zero pixel is foreground) as (H, W) bool."""
    m = _read_pil(Path(path)) if Path(path).suffix.lower() in (".gif", ".tif", ".tiff") else None
    if m is None:
        m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if m is None:
            raise FileNotFoundError(f"cannot read mask {path}")
    if m.ndim == 3:
        m = m.max(axis=2)
    return m > 0


def _read_pil(path: Path) -> np.ndarray:
    from PIL import Image

    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            import tifffile

            return np.asarray(tifffile.imread(str(path)))
        except Exception:  # noqa: BLE001 - fall back to PIL for TIFF flavours tifffile rejects
            pass
    with Image.open(path) as im:
        im.seek(0)
        if im.mode == "P":
            im = im.convert("RGB") if "transparency" not in im.info else im.convert("RGBA")
        return np.asarray(im)


def _to_uint8(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    hi = a.max() if a.max() > 0 else 1.0
    return np.clip(a / hi * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _key(path: Path) -> str:
    """Pairing key: the first run of digits of the file name (DRIVE ``21_training`` <-> ``21_manual1``), else the
    stem with common mask suffixes removed."""
    m = re.search(r"\d+", path.stem)
    if m:
        return str(int(m.group()))
    return re.sub(r"(_mask|_manual\d*|_label|_gt|_fov)$", "", path.stem)


def _list_images(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def load_folder_pair(images: Path, masks: Path, fov: Path | None = None, *, group: str = "") -> list[Sample]:
    """Load every image of ``images`` with its mask in ``masks`` (and FOV mask in ``fov``), paired by file name.

    Files pair on the first number in their names (DRIVE: ``21_training.tif`` / ``21_manual1.gif`` /
    ``21_training_mask.gif``), or on the stem without a ``_mask``/``_manual1``/``_gt`` suffix.

    Raises:
        FileNotFoundError: a folder is missing or empty, or an image has no mask.
    """
    for d in (images, masks) + ((fov,) if fov else ()):
        if not Path(d).is_dir():
            raise FileNotFoundError(f"not a folder: {d}")
    imgs = _list_images(images)
    if not imgs:
        raise FileNotFoundError(f"no images in {images}")
    mask_by_key = {_key(p): p for p in _list_images(masks)}
    fov_by_key = {_key(p): p for p in _list_images(fov)} if fov else {}
    out = []
    for p in imgs:
        k = _key(p)
        if k not in mask_by_key:
            raise FileNotFoundError(f"no mask for {p.name} in {masks}")
        image = read_image(p)
        mask = read_mask(mask_by_key[k])
        if mask.shape != image.shape[:2]:
            raise ValueError(f"{p.name}: mask {mask.shape} does not match image {image.shape[:2]}")
        if fov:
            if k not in fov_by_key:
                raise FileNotFoundError(f"no FOV mask for {p.name} in {fov}")
            f = read_mask(fov_by_key[k])
        else:
            f = np.ones_like(mask)
        out.append(Sample(name=p.stem, image=image, mask=mask, fov=f, group=group))
    return out


def load_drive(root: Path, split: Literal["training", "test"]) -> list[Sample]:
    """DRIVE (Staal et al. 2004): ``training`` = images 21-40, ``test`` = 01-20, 1st_manual masks, FOV masks."""
    d = Path(root) / ("training" if split == "training" else "testing")
    return load_folder_pair(d / "images", d / "1st_manual", d / "mask")


def is_drive(root: Path) -> bool:
    return (Path(root) / "training" / "1st_manual").is_dir() and (Path(root) / "testing" / "1st_manual").is_dir()


def load_sim_export(root: Path) -> list[Sample]:
    """A simulated export (``safear sim export``, see docs/dataset.md and docs/segmentation.md): one sub-folder per
    "video" (fold), each with ``images/`` (left rectified BGR, working size) and ``masks/`` (vessel truth)."""
    root = Path(root)
    folds = sorted(d for d in root.iterdir() if d.is_dir() and (d / "images").is_dir() and (d / "masks").is_dir())
    if not folds:
        raise FileNotFoundError(f"{root}: no fold folders with images/ and masks/ (see docs/segmentation.md)")
    out: list[Sample] = []
    for d in folds:
        out += load_folder_pair(d / "images", d / "masks", group=d.name)
    return out


# ----------------------------------------------------------------------------------------------- normalisation
def in_channels(norm: Normalisation) -> int:
    return 1 if norm == "green_clahe" else 3


def normalise(image: np.ndarray, norm: Normalisation, fov: np.ndarray | None = None) -> np.ndarray:
    """Network input for one BGR image.

    Args:
        image: (H, W, 3) uint8 BGR.
        norm: "bgr_standardise" - each channel to zero mean, unit variance over the image (robust to exposure and
            tint); "green_clahe" - the fundus-image standard: green channel, CLAHE (clip 2, 8x8 tiles), then
            standardised over the FOV.
        fov: (H, W) bool, pixels the statistics are taken over; None = all.

    Returns:
        (C, H, W) float32, C = ``in_channels(norm)``.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 BGR, got {image.shape} {image.dtype}")
    if norm == "green_clahe":
        g = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(image[..., 1])
        x = g.astype(np.float32)[None]
    elif norm == "bgr_standardise":
        if fov is None:
            # The live path (every frame): OpenCV's one-pass per-channel mean and population std, the same
            # statistics as numpy's, at a fraction of the cost.
            mean, std = (v.reshape(3) for v in cv2.meanStdDev(image))
            x = cv2.subtract(image, tuple(mean.tolist()) + (0.0,), dtype=cv2.CV_32F)
            x = cv2.multiply(x, tuple((1.0 / (std + 1.0)).tolist()) + (0.0,))
            return np.ascontiguousarray(x.transpose(2, 0, 1))
        x = image.astype(np.float32).transpose(2, 0, 1)
    else:
        raise ValueError(f"unknown normalisation {norm!r}")
    sel = x[:, fov] if fov is not None else x.reshape(x.shape[0], -1)
    mean = sel.mean(axis=1)[:, None, None]
    std = sel.std(axis=1)[:, None, None] + 1.0  # +1 grey level: flat images stay finite
    x = (x - mean) / std
    if fov is not None:
        x = x * fov[None]
    return np.ascontiguousarray(x, dtype=np.float32)


# ------------------------------------------------------------------------------------------------------ sampler
class PatchSampler:
    """Random square patches with vessel-biased centres and flip/rotate augmentation.

    A fraction ``fg_fraction`` of patches is centred on a random vessel pixel, the rest on a random FOV pixel, so
    thin vessels (a few % of pixels) are seen often without losing the background's variety. Images are reflect-
    padded by half a patch so any pixel can be a centre.

    Args:
        inputs: per image (C, H, W) float32 normalised inputs.
        masks, fovs: per image (H, W) bool.
        patch: patch side, px.
        fg_fraction: share of vessel-centred patches.
        seed: the sampler's own generator seed.
    """

    def __init__(self, inputs: Sequence[np.ndarray], masks: Sequence[np.ndarray], fovs: Sequence[np.ndarray], *,
                 patch: int = 128, fg_fraction: float = 0.5, seed: int = 0) -> None:
        if not inputs:
            raise ValueError("no training images")
        self.patch = patch
        self.fg_fraction = fg_fraction
        self.rng = np.random.default_rng(seed)
        h = patch // 2
        pad = ((h, patch - h), (h, patch - h))
        self.x = [np.pad(a, ((0, 0),) + pad, mode="reflect") for a in inputs]
        self.y = [np.pad(m, pad, mode="constant") for m in masks]
        self.f = [np.pad(f, pad, mode="constant") for f in fovs]
        self.fg = [np.flatnonzero(m) for m in masks]
        self.all = [np.flatnonzero(f) for f in fovs]
        self.widths = [m.shape[1] for m in masks]

    def sample(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw ``n`` patches: inputs (n, C, p, p) float32, targets (n, 1, p, p) float32, weights (n, 1, p, p)
        float32 (1 inside the FOV, else 0)."""
        p = self.patch
        c = self.x[0].shape[0]
        xs = np.empty((n, c, p, p), np.float32)
        ys = np.empty((n, 1, p, p), np.float32)
        ws = np.empty((n, 1, p, p), np.float32)
        imgs = self.rng.integers(0, len(self.x), n)
        fg = self.rng.random(n) < self.fg_fraction
        ops = self.rng.integers(0, 8, n)
        for i in range(n):
            k = imgs[i]
            pool = self.fg[k] if fg[i] and self.fg[k].size else self.all[k]
            idx = pool[self.rng.integers(0, pool.size)]
            r, q = divmod(int(idx), self.widths[k])  # centre in the unpadded image = top-left in the padded one
            xs[i] = _aug(self.x[k][:, r:r + p, q:q + p], ops[i])
            ys[i, 0] = _aug(self.y[k][r:r + p, q:q + p], ops[i])
            ws[i, 0] = _aug(self.f[k][r:r + p, q:q + p], ops[i])
        return xs, ys, ws

    def batches(self, n_patches: int, batch: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        done = 0
        while done < n_patches:
            b = min(batch, n_patches - done)
            yield self.sample(b)
            done += b


def _aug(a: np.ndarray, op: int) -> np.ndarray:
    """One of the 8 dihedral transforms (rotations by 90 degrees, with or without a flip) on the last two axes."""
    if op & 4:
        a = a[..., ::-1]
    return np.rot90(a, k=op & 3, axes=(-2, -1))
