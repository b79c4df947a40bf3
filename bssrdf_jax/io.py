"""Image I/O through OpenImageIO: EXR (float32, linear) and PNG (sRGB-encoded); atomic files.

Every file the package writes goes through :func:`atomic_path`: to a temporary file in the same
folder, then renamed, so a failure never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

__all__ = [
    "atomic_path",
    "auto_exposure",
    "check_writable",
    "read_attributes",
    "read_image",
    "srgb_encode",
    "write_image",
    "write_json",
]


def check_writable(path) -> None:
    """Raise (before any work) unless a file can be written at ``path``: its nearest existing
    folder must be a folder, and writable (the missing ones below it are created on writing)."""
    path = Path(path).absolute()
    ancestor = next(p for p in path.parents if p.exists())
    if not ancestor.is_dir():
        raise NotADirectoryError(f"cannot write {path}: {ancestor} is a file, not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise PermissionError(f"cannot write {path}: the folder {ancestor} is not writable")


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path`` (same suffix) to write; on success it replaces
    ``path`` in one rename, on an exception it is removed.  Parent folders are created."""
    path = Path(path)
    check_writable(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~umask)  # as an ordinary new file (mkstemp makes it private)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_json(path, payload, indent: int = 2) -> Path:
    """Write ``payload`` as JSON to ``path``, atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w") as handle:
            json.dump(payload, handle, indent=indent)
            handle.write("\n")
    return Path(path)


def auto_exposure(image: np.ndarray, mask=None) -> float:
    """Stops (for :func:`write_image`'s PNG ``exposure``) that bring the 99th percentile of the
    brightest channel over ``mask`` (H, W) (default: every pixel) to 0.9."""
    image = np.asarray(image)
    values = image[mask] if mask is not None else image.reshape(-1, image.shape[-1])
    level = float(np.percentile(values.max(axis=-1), 99)) if values.size else 0.0
    return float(np.log2(0.9 / level)) if level > 0 else 0.0


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] to the sRGB transfer curve (IEC 61966-2-1)."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _check_image(image, png: bool) -> np.ndarray:
    array = np.asarray(image, dtype=np.float32)
    if array.ndim == 2:
        array = array[..., None]
    allowed = (1, 3, 4) if png else range(1, 65)
    if array.ndim != 3 or array.shape[2] not in allowed or array.shape[0] < 1 or array.shape[1] < 1:
        what = "(H, W), (H, W, 1), (H, W, 3) or (H, W, 4)" if png else "(H, W) or (H, W, C) with 1 <= C <= 64"
        raise ValueError(f"image must have shape {what}, got {np.shape(image)}")
    return array


def write_image(path, image, exposure: float = 0.0, attributes: dict | None = None) -> Path:
    """Write ``image`` (H, W, C) to ``path``; the format follows the extension.

    Args:
        path: ``.exr`` (float32 linear, attributes stored as strings) or ``.png`` (8-bit sRGB after
            multiplying by ``2**exposure`` and clipping to [0, 1]).
        image: linear radiance, finite.
        exposure: stops applied before PNG encoding (ignored for EXR).
        attributes: EXR metadata; values that are not strings are stored as JSON strings.
    Returns:
        the path written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".exr", ".png"):
        raise ValueError(f"path must end in .exr or .png, got {path.name!r}")
    array = _check_image(image, png=suffix == ".png")
    if not np.all(np.isfinite(array)):
        raise ValueError("image contains NaN or inf values; refusing to write it")
    h, w, c = array.shape
    if suffix == ".exr":
        spec = oiio.ImageSpec(w, h, c, "float")
        for key, value in (attributes or {}).items():
            spec.attribute(str(key), value if isinstance(value, str) else json.dumps(value))
        pixels = array
    else:
        spec = oiio.ImageSpec(w, h, c, "uint8")
        pixels = np.round(srgb_encode(array * 2.0**exposure) * 255.0).astype(np.uint8)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(tmp)
        if out is None or not out.open(tmp, spec):
            raise OSError(f"cannot open {path} for writing: {oiio.geterror()}")
        ok = out.write_image(pixels)
        out.close()
        if not ok:
            raise OSError(f"cannot write {path}: {oiio.geterror()}")
    return path


def read_image(path, allow_nonfinite: bool = False) -> np.ndarray:
    """Read an image as float32 (H, W, C); PNG/JPEG values are decoded from sRGB to linear.

    Raises ValueError for NaN or inf pixels unless ``allow_nonfinite``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no image at {path}")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ValueError(f"cannot read {path} as an image: {oiio.geterror()}")
    try:
        spec = inp.spec()
        pixels = inp.read_image(format="float")
    finally:
        inp.close()
    if pixels is None:
        raise ValueError(f"cannot decode the pixels of {path}")
    array = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    if path.suffix.lower() in (".png", ".jpg", ".jpeg"):
        array = np.where(array <= 0.04045, array / 12.92, ((array + 0.055) / 1.055) ** 2.4).astype(np.float32)
    if not allow_nonfinite and not np.all(np.isfinite(array)):
        bad = int(np.sum(~np.isfinite(array).all(axis=-1)))
        raise ValueError(f"{path} has {bad} pixels with NaN or inf values")
    return array


def read_attributes(path) -> dict:
    """The string metadata of an image (EXR attributes written by :func:`write_image`)."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ValueError(f"cannot read {path} as an image: {oiio.geterror()}")
    try:
        spec = inp.spec()
        return {p.name: p.value for p in spec.extra_attribs}
    finally:
        inp.close()
