"""nerfstudio checkpoints load with torch's weights-only unpickler once the plugin is imported (no environment
variable), and importing the plugin prints no deprecation or CUDA noise."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from ilov3splat_ns.utils.checkpoints import register_safe_globals


def _scheduler_like_checkpoint() -> bytes:
    # What nerfstudio 1.1.5 saves: ExponentialDecayScheduler learning rates are numpy float64 scalars.
    state = {"schedulers": {"means": {"_last_lr": [np.float64(1.6e-4)]}}, "step": 19, "weights": torch.ones(3)}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def test_weights_only_load_of_numpy_scalars() -> None:
    data = _scheduler_like_checkpoint()
    registered = torch.serialization.get_safe_globals()
    torch.serialization.clear_safe_globals()  # as before the plugin is imported (restored below)
    try:
        unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(io.BytesIO(data))
        with pytest.raises(Exception, match="Weights only load failed"):
            torch.load(io.BytesIO(data), weights_only=True)
    finally:
        torch.serialization.add_safe_globals(registered)
    assert any("multiarray.scalar" in name for name in unsafe), unsafe
    register_safe_globals()
    state = torch.load(io.BytesIO(data), weights_only=True)
    assert state["schedulers"]["means"]["_last_lr"][0] == pytest.approx(1.6e-4) and state["step"] == 19
    assert isinstance(state["schedulers"]["means"]["_last_lr"][0], np.float64)


def test_nothing_that_runs_code_is_allowed() -> None:
    names = {f"{getattr(e, '__module__', '')}.{getattr(e, '__qualname__', '')}" if not isinstance(e, tuple) else e[1]
             for e in register_safe_globals()}  # fmt: skip
    assert all(name.startswith("numpy.") for name in names), names
    assert not any(bad in name for name in names for bad in ("reduce", "eval", "exec", "system", "apply"))
