"""Third-party notices that tell a user of our commands nothing they can act on, silenced precisely.

- nerfstudio 1.1.5 uses torch APIs deprecated since torch 2.4 (`torch.jit.script`, `torch.cuda.amp.custom_fwd`,
  `custom_bwd`, `GradScaler`); every command that imports it printed several FutureWarnings, `--help` included.
- torch logs "No CUDA runtime is found, using CUDA_HOME=..." when it first imports its C++-extension helper on a
  machine without CUDA (a CPU run is the supported case, not a problem).

Only these exact messages are filtered; every other warning still shows. Installed when the package is imported.
"""

from __future__ import annotations

import logging
import warnings

_DEPRECATED_TORCH_APIS = (
    r"`torch\.(jit\.script|cuda\.amp\.(custom_fwd|custom_bwd|GradScaler))(\(args\.\.\.\))?` is deprecated"
)
"""FutureWarning messages torch gives for the deprecated APIs nerfstudio 1.1.5 calls."""

_NO_CUDA_NOTICE = "No CUDA runtime is found"


class _DropNoCudaNotice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_NO_CUDA_NOTICE)


_installed = False


def quiet_third_party_notices() -> None:
    """Filter nerfstudio's torch deprecation FutureWarnings and torch's CPU-only CUDA notice (once)."""
    global _installed
    if _installed:
        return
    warnings.filterwarnings("ignore", message=_DEPRECATED_TORCH_APIS, category=FutureWarning)
    logging.getLogger("torch.utils.cpp_extension").addFilter(_DropNoCudaNotice())
    _installed = True
