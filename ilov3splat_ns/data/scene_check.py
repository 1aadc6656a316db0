"""Check a nerfstudio-format scene before nerfstudio parses it, so our users' mistakes read as one line each.

nerfstudio's dataparser turns a missing transforms.json, a frame whose image is missing, an image whose size
differs from transforms.json or a scene too small for its eval split into tracebacks (or into a message about a
stale semantic cache, which rebuilding does not fix). `check_nerfstudio_scene` runs first, from the data manager
(`Ilov3SplatDataManager.__init__`), and reads only transforms.json and the image headers:

- the scene folder and transforms.json exist and parse, with a non-empty `frames` list;
- every frame has a `file_path` and a 4x4 (or 3x4) finite `transform_matrix`; its image (and its `mask_path` /
  `depth_file_path`, when given) exists and is a readable image;
- the image's pixel size equals the frame's (or the file's) `w` x `h`;
- the split leaves at least one train and one eval frame (`--eval-mode fraction|interval|filename|all`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from ilov3splat_ns.errors import Ilov3SplatError

TRANSFORMS_NAME = "transforms.json"
_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


class SceneError(Ilov3SplatError):
    """A scene folder is not a usable nerfstudio scene; the message names the file and the fix."""


def _transforms_path(data: Path) -> Tuple[Path, Path]:
    """(scene folder, transforms.json) of `--data` (a folder, or the transforms file itself)."""
    data = Path(data)
    if data.suffix == ".json":
        return data.parent, data
    return data, data / TRANSFORMS_NAME


def _image_size(path: Path, what: str, frame: int) -> Tuple[int, int]:
    """(width, height) of an image file, checked to be readable (header and chunk checksums, no decoding)."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise SceneError(
            f"{path}: {what} of frame {frame} not found (listed in {TRANSFORMS_NAME}); add the file or remove the frame"
        )
    try:
        with Image.open(path) as image:
            size = image.size
            image.verify()
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as err:
        raise SceneError(
            f"{path}: {what} of frame {frame} is not a readable image ({type(err).__name__}); replace the file"
        ) from None
    return int(size[0]), int(size[1])


def _resolve(scene_dir: Path, file_path: str) -> Path:
    """A frame's file as nerfstudio finds it: relative to the scene folder; a missing extension is looked up."""
    path = Path(file_path)
    path = path if path.is_absolute() else scene_dir / path
    if path.suffix or path.is_file():
        return path
    return next((path.with_suffix(ext) for ext in _IMAGE_EXTENSIONS if path.with_suffix(ext).is_file()), path)


def _split_sizes(num_frames: int, names: List[str], eval_mode: str, fraction: float, interval: int) -> Tuple[int, int]:
    """(train, eval) frame counts of nerfstudio's split rules."""
    if eval_mode == "fraction":
        train = math.ceil(num_frames * fraction)
        return train, num_frames - train
    if eval_mode == "interval":
        eval_count = sum(1 for i in range(num_frames) if i % interval == 0)
        return num_frames - eval_count, eval_count
    if eval_mode == "filename":
        return sum("train" in Path(n).name for n in names), sum("eval" in Path(n).name for n in names)
    return num_frames, num_frames  # "all"


def check_nerfstudio_scene(
    data: Path,
    eval_mode: str = "fraction",
    train_split_fraction: float = 0.9,
    eval_interval: int = 8,
) -> Dict[str, Path]:
    """Validate a nerfstudio scene (see the module docstring); return view stem -> image path of every frame.

    Raises:
        SceneError: one line naming the file (or flag) and the fix.
    """
    scene_dir, transforms = _transforms_path(Path(data))
    if not scene_dir.is_dir():
        raise SceneError(f"--data {data}: no such folder; pass the scene folder that holds {TRANSFORMS_NAME}")
    if not transforms.is_file():
        raise SceneError(
            f"{transforms}: not found; a nerfstudio scene needs it (make one with ns-process-data, or pass the "
            f"folder that holds it to --data)"
        )
    try:
        meta = json.loads(transforms.read_text(encoding="utf8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise SceneError(f"{transforms}: not valid JSON ({err}); fix or regenerate the file") from None
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise SceneError(f"{transforms}: needs a non-empty 'frames' list; regenerate it with ns-process-data")
    if not 0.0 < train_split_fraction <= 1.0:
        raise SceneError(f"--train-split-fraction {train_split_fraction}: must be in (0, 1]")
    if eval_interval < 1:
        raise SceneError(f"--eval-interval {eval_interval}: must be at least 1")

    images: Dict[str, Path] = {}
    names: List[str] = []
    for index, frame in enumerate(frames):
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise SceneError(f"{transforms}: frame {index} has no 'file_path'")
        _check_pose(transforms, index, frame.get("transform_matrix"))
        path = _resolve(scene_dir, frame["file_path"])
        width, height = _image_size(path, "image", index)
        expected = _frame_size(meta, frame)
        if expected is not None and expected != (width, height):
            raise SceneError(
                f"{path}: image is {width}x{height} but {transforms.name} says {expected[0]}x{expected[1]} (w x h) "
                f"for frame {index}; fix 'w'/'h' in {transforms.name} or resize the image"
            )
        for key, what in (("mask_path", "mask"), ("depth_file_path", "depth image")):
            if isinstance(frame.get(key), str):
                _image_size(_resolve(scene_dir, frame[key]), what, index)
        images[path.stem] = path
        names.append(frame["file_path"])

    train, evaluation = _split_sizes(len(frames), names, eval_mode, train_split_fraction, eval_interval)
    if train < 1 or evaluation < 1:
        raise SceneError(
            f"{transforms}: {len(frames)} frame(s) give {train} train and {evaluation} eval frame(s) with "
            f"--eval-mode {eval_mode}; add frames, lower --train-split-fraction, or use --eval-mode all"
        )
    return images


def _frame_size(meta: Dict[str, Any], frame: Dict[str, Any]) -> Optional[Tuple[int, int]]:
    """(w, h) a frame declares (its own or the file's), or None when it declares none."""
    width, height = frame.get("w", meta.get("w")), frame.get("h", meta.get("h"))
    if width is None or height is None:
        return None
    try:
        return int(width), int(height)
    except (TypeError, ValueError):
        return None


def _check_pose(transforms: Path, index: int, matrix: Any) -> None:
    rows = matrix if isinstance(matrix, list) else None
    ok = (
        rows is not None
        and len(rows) in (3, 4)
        and all(isinstance(r, list) and len(r) == 4 for r in rows)
        and all(isinstance(v, (int, float)) and math.isfinite(v) for r in rows for v in r)
    )
    if not ok:
        raise SceneError(f"{transforms}: frame {index} needs a 4x4 'transform_matrix' of finite numbers")


def check_dataparser_scene(dataparser_config: Any, data: Optional[Path] = None) -> Optional[Dict[str, Path]]:
    """`check_nerfstudio_scene` for a nerfstudio-data dataparser config (others are left to their own checks).

    Args:
        dataparser_config: the data manager's dataparser config.
        data: the data manager's own `data` override, if set.

    Returns:
        View stem -> image path, or None when the dataparser is not nerfstudio-data.
    """
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    if not isinstance(dataparser_config, NerfstudioDataParserConfig):
        return None
    return check_nerfstudio_scene(
        Path(data if data is not None else dataparser_config.data),
        eval_mode=dataparser_config.eval_mode,
        train_split_fraction=dataparser_config.train_split_fraction,
        eval_interval=dataparser_config.eval_interval,
    )
