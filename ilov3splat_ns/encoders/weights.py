"""The one weights resolver: where model checkpoints are looked for, and the one offline behaviour.

Every foundation model (SAM, CLIP, DINOv2) is loaded from a local file: an explicit path, a URL's cached download in
torch.hub's checkpoint folder, or a tag's file in the Hugging Face cache. When the file is missing and cannot be
downloaded (offline: a cheap reachability check first, never a minute of retries), the error is one line naming the
file to place, where, and the flag that points at it.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Optional, Union

import torch
from torch import nn

from ilov3splat_ns.errors import Ilov3SplatError


class WeightsError(Ilov3SplatError):
    """A weights file cannot be read or does not fit its model."""


class MissingWeightsError(WeightsError, FileNotFoundError):
    """Model weights are not available locally (and could not be downloaded)."""


def checkpoint_dir() -> Path:
    """Where torch.hub keeps downloaded checkpoints: $TORCH_HOME/hub/checkpoints (default ~/.cache/torch/...)."""
    return Path(torch.hub.get_dir()) / "checkpoints"


def _is_url(value: str) -> bool:
    return value.startswith(("http://", "https://"))


def weights_name(source: Optional[Union[str, Path]], default_name: str) -> str:
    """What identifies a weights file in the stage config hash: its file name (moving the file changes nothing)."""
    if source is None:
        return default_name
    return Path(str(source).split("?")[0]).name if _is_url(str(source)) else Path(source).name


def resolve_weights_file(
    what: str,
    flag: str,
    source: Optional[Union[str, Path]],
    default_name: str,
    default_url: Optional[str],
    download: bool,
) -> Path:
    """Local path of a checkpoint: an explicit file, a URL's cached download, or the default file name.

    Args:
        what: human name for messages ("SAM vit_h checkpoint").
        flag: the CLI flag that sets `source` ("--sam-checkpoint").
        source: a file path, a URL, or None (the default file in checkpoint_dir()).
        default_name: file name of the default checkpoint.
        default_url: where the default is downloaded from (None: no download).
        download: whether a missing file may be downloaded.

    Raises:
        MissingWeightsError: with the expected path, the URL and the flag.
    """
    if source is not None and not _is_url(str(source)):
        path = Path(source).expanduser()
        if not path.is_file():
            raise MissingWeightsError(f"{what} not found at {path}: pass an existing file to {flag}")
        return path
    url = str(source) if source is not None else default_url
    name = weights_name(source, default_name)
    path = checkpoint_dir() / name
    if path.is_file():
        return path
    hint = (
        (f"download {url} to {path} (TORCH_HOME={os.environ.get('TORCH_HOME', '~/.cache/torch')}) or pass {flag} PATH")
        if url
        else f"put it at {path} or pass {flag} PATH"
    )
    if not download or url is None:
        raise MissingWeightsError(
            f"{what} not found at {path}" + (" (--no-download)" if url and not download else "") + f": {hint}"
        )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.hub.download_url_to_file(url, str(path), progress=True)
    except Exception as err:  # offline, proxy, HTTP error: all the same to the user
        raise MissingWeightsError(
            f"{what} not found at {path} and its download failed ({type(err).__name__}: {one_line(err)}): {hint}"
        ) from None
    return path


def one_line(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def load_state_dict_file(path: Path, what: str, flag: str) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise WeightsError(
            f"{path}: cannot read the {what} ({type(err).__name__}: {one_line(err)}); "
            f"re-download it or pass another file to {flag}"
        ) from None
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    if not isinstance(state, dict):
        raise WeightsError(f"{path}: not a state dict ({type(state).__name__}); pass a {what} to {flag}")
    return state


def load_into(model: nn.Module, state: dict, path: Path, what: str, flag: str) -> None:
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise WeightsError(
            f"{path}: does not fit the chosen {what} architecture ({one_line(err, 120)}); check "
            f"{flag} and the model type"
        ) from None


def reachable(host: str, port: int = 443, timeout: float = 5.0) -> bool:
    """Whether a TCP connection to host:port opens (a cheap offline check before a download)."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False
