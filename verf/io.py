"""Reading a check's inputs from files: images, poses, intrinsics, maps.

Every reader turns a bad file into a typed :class:`~verf.errors.VerfError` that
names the file: missing, not UTF-8, not JSON, nested too deeply, the wrong
numbers. :func:`read_image` is the one image reader of verf (the CLI and every
dataset loader use it): 8- and 16-bit files are scaled to [0, 1], float files
are taken as they are (already [0, 1]; never divided by 255), gray is repeated
to RGB and an alpha channel is composited over white (the NeRF convention).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from verf.camera import Intrinsics
from verf.errors import ImageFileError, InvalidInputError, real_array
from verf.maps.base import SceneMap
from verf.poses import check_pose

MAX_TEXT_BYTES = 1 << 20
"""Largest pose or intrinsics file read, bytes (a pose is 16 numbers)."""
FLOAT_RANGE_TOLERANCE = 1e-3
"""How far outside [0, 1] a float image may stray (rounding) before it is refused instead of clipped."""


def is_file(path: Path) -> bool:
    """``path.is_file()`` that answers False instead of raising for names the OS refuses (too long, NUL bytes)."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def image_to_rgb(raw: np.ndarray, source: str = "image") -> np.ndarray:
    """A decoded image as OpenCV returns it (BGR / BGRA / gray; uint8, uint16 or float) -> float32 RGB in [0, 1].

    Alpha is composited over white. Other integer types (int8, int16, int32, uint32) are refused: their range is
    not known, and guessing one would silently darken or saturate the frame.
    """
    if not isinstance(raw, np.ndarray) or raw.size == 0:
        raise ImageFileError(f"{source}: no pixels")
    if raw.dtype == np.uint8:
        img = raw.astype(np.float32) / 255.0
    elif raw.dtype == np.uint16:
        img = raw.astype(np.float32) / 65535.0
    elif raw.dtype.kind == "f":
        if not np.all(np.isfinite(raw)):
            raise ImageFileError(f"{source}: the floating-point pixels hold NaN or infinite values")
        lo, hi = float(raw.min()), float(raw.max())
        if lo < -FLOAT_RANGE_TOLERANCE or hi > 1.0 + FLOAT_RANGE_TOLERANCE:
            raise ImageFileError(
                f"{source}: floating-point pixels must lie in [0, 1] (they are taken as they are), got range "
                f"[{lo:.4g}, {hi:.4g}]; tone-map or rescale the image, or save it as 8- or 16-bit"
            )
        img = np.clip(raw.astype(np.float32), 0.0, 1.0)
    else:
        raise ImageFileError(
            f"{source}: {raw.dtype} pixels are not supported (their range is unknown); save the image as 8- or "
            "16-bit unsigned, or as floating point in [0, 1]"
        )
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3:
        raise ImageFileError(f"{source}: expected a 2-D image, got an array of shape {raw.shape}")
    c = img.shape[2]
    if c == 1:
        return np.ascontiguousarray(np.repeat(img, 3, axis=2))
    if c == 2:  # gray + alpha
        gray, alpha = img[:, :, :1], img[:, :, 1:2]
        return np.ascontiguousarray(np.repeat(gray * alpha + (1.0 - alpha), 3, axis=2))
    if c == 4:
        alpha = img[:, :, 3:4]
        img = img[:, :, :3] * alpha + (1.0 - alpha)
    elif c != 3:
        raise ImageFileError(f"{source} has {c} channels; expected 1 (gray), 2 (gray + alpha), 3 (RGB) or 4 (RGBA)")
    return np.ascontiguousarray(img[:, :, ::-1])  # BGR -> RGB


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _check_png(data: bytes, p: Path) -> None:
    """A PNG's chunks and checksums, checked by Pillow before OpenCV decodes it: libpng, inside OpenCV, prints its own
    error for a corrupt file straight to the process's stderr (past OpenCV's log level), so the user would see
    "libpng error: ..." before our message."""
    if not data.startswith(_PNG_SIGNATURE):
        return
    from io import BytesIO

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(BytesIO(data)) as im:
            im.verify()
    except UnidentifiedImageError:  # its message names the in-memory buffer, not the file
        raise ImageFileError(f"cannot decode image {p}: a corrupt or truncated PNG (its header cannot be read)") from None
    except Exception as e:  # Pillow raises OSError, SyntaxError or ValueError for a broken file
        raise ImageFileError(f"cannot decode image {p}: a corrupt or truncated PNG ({type(e).__name__}: {e})") from None


def read_image(path: str | os.PathLike) -> np.ndarray:
    """An image file -> float32 RGB (H, W, 3) in [0, 1]; ImageFileError if missing, undecodable or unsupported."""
    import cv2

    p = Path(path)
    if not is_file(p):
        raise ImageFileError(f"image file not found: {p}")
    try:
        data = p.read_bytes()  # read once: checked, then decoded from memory
    except OSError as e:
        raise ImageFileError(f"cannot read image {p}: {e.strerror or e}") from None
    if not data:
        raise ImageFileError(f"cannot decode image {p}: the file is empty")
    _check_png(data, p)
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # a broken file gets our message, not libpng's
    try:
        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise ImageFileError(f"cannot decode image {p}: {str(e).strip().splitlines()[-1]}") from None
    finally:
        cv2.utils.logging.setLogLevel(level)
    if raw is None or raw.size == 0:
        raise ImageFileError(f"cannot decode image {p}: not an image file, or it is empty or truncated")
    return image_to_rgb(raw, f"image {p}")


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    import cv2

    u8 = np.clip(np.asarray(image, dtype=np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    try:
        ok = cv2.imwrite(str(path), cv2.cvtColor(u8, cv2.COLOR_RGB2BGR))
    except cv2.error as e:
        raise InvalidInputError(f"could not write image {path}: {str(e).strip().splitlines()[-1]}") from None
    if not ok:
        raise InvalidInputError(f"could not write image {path} (unknown extension, or the folder is not writable)")


def read_text(path: Path, what: str) -> str:
    """The UTF-8 text of a small input file, or InvalidInputError naming what was wrong with it."""
    if not is_file(path):
        raise InvalidInputError(f"{what} file not found: {path}")
    try:
        size = path.stat().st_size
        if size > MAX_TEXT_BYTES:
            raise InvalidInputError(f"{what} file {path} is {size} bytes; a {what} file holds a few numbers "
                                    f"(at most {MAX_TEXT_BYTES} bytes)")
        data = path.read_bytes()
    except OSError as e:
        raise InvalidInputError(f"cannot read {what} file {path}: {e.strerror or e}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InvalidInputError(f"{what} file {path} is not UTF-8 text (byte {e.start}); save it as UTF-8 JSON or "
                                "plain text") from None


def parse_json(text: str, what: str) -> object:
    """JSON text -> Python object; InvalidInputError for bad or too deeply nested JSON."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InvalidInputError(f"{what} is not valid JSON: {e}") from None
    except RecursionError:
        raise InvalidInputError(f"{what}: the JSON is nested too deeply to be a pose or intrinsics") from None


def _numbers(obj: object, what: str) -> np.ndarray:
    """A nested list of real numbers -> float64 array; bool, str, None and ragged lists are refused."""
    stack, seen = [obj], 0
    while stack:  # iterative, so no nesting depth can overflow the stack
        item = stack.pop()
        seen += 1
        if isinstance(item, bool) or seen > 1000:
            raise InvalidInputError(f"{what} must hold only numbers in a 4x4 list (no true/false, a few dozen values)")
        if isinstance(item, list):
            stack.extend(item)
    try:
        return real_array(obj, what, finite=False)
    except InvalidInputError as e:
        raise InvalidInputError(f"{e}: only numbers, in rows of equal length (no true/false, text or null)") from None


def read_pose(path_or_text: str | os.PathLike) -> np.ndarray:
    """A 4x4 world_from_cam from a .json ({"world_from_cam": [[...]]} or a nested list) or a text file of 16 numbers."""
    p = Path(path_or_text)
    text = read_text(p, "pose")
    what = f"pose file {p}"
    if p.suffix.lower() == ".json":
        obj = parse_json(text, what)
        if isinstance(obj, dict):
            if "world_from_cam" not in obj and "pose" not in obj:
                raise InvalidInputError(f"{what}: a JSON object must have a 'world_from_cam' 4x4 matrix")
            obj = obj.get("world_from_cam", obj.get("pose"))
        M = _numbers(obj, what)
    else:
        try:
            M = np.asarray([float(x) for x in text.replace(",", " ").split()], dtype=np.float64)
        except ValueError as e:
            raise InvalidInputError(f"cannot parse {what}: {e}; expected 16 (or 12) numbers") from None
    if M.size == 12:
        M = np.vstack([M.reshape(3, 4), [0, 0, 0, 1]])
    if M.size != 16:
        raise InvalidInputError(f"{what} must hold a 4x4 (or 3x4) matrix, found {M.size} numbers")
    return check_pose(M.reshape(4, 4), f"pose in {p}")


def read_intrinsics(spec: str | os.PathLike) -> Intrinsics:
    """Intrinsics from a JSON file {fx, fy, cx, cy, width, height} or the string 'fx,fy,cx,cy,width,height'."""
    p = Path(spec)
    text_spec = os.fspath(spec)
    if is_file(p):
        obj = parse_json(read_text(p, "intrinsics"), f"intrinsics file {p}")
        try:
            return Intrinsics.from_dict(obj)
        except InvalidInputError as e:
            raise InvalidInputError(f"intrinsics file {p}: {e}") from None
    if not isinstance(text_spec, str):
        raise InvalidInputError(f"intrinsics {text_spec!r}: give a JSON file or 'fx,fy,cx,cy,width,height'")
    parts = text_spec.split(",")
    if len(parts) != 6:
        looks_like_file = text_spec.lower().endswith(".json") or os.sep in text_spec
        if looks_like_file:
            raise InvalidInputError(f"intrinsics file not found: {text_spec}")
        raise InvalidInputError(
            f"intrinsics {text_spec[:80]!r}: give a JSON file or 'fx,fy,cx,cy,width,height' (6 comma-separated numbers)")
    try:
        values = [float(x) for x in parts]
    except ValueError:
        raise InvalidInputError(f"intrinsics {text_spec[:80]!r}: all six values must be numbers") from None
    return Intrinsics(*values)


def load_map(spec: str) -> SceneMap:
    """A map from a file (any format of ``verf.maps.MAP_FORMATS``: .npz mesh, .pt MPI, .ply / .splat Gaussians)
    or 'builtin:NAME' (a built-in scene's map)."""
    if str(spec).startswith("builtin:"):
        from verf.scenes import build_scene

        return build_scene(str(spec).split(":", 1)[1]).map
    from verf.maps import load_map_file

    return load_map_file(spec)
