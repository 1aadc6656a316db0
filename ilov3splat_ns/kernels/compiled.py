"""torch.compile with a clean fallback: a function that runs compiled where the compiler works, eagerly elsewhere.

Many small tensor ops on a GPU are bound by their launches on the host (~10–30 µs each, forward and backward),
not by the GPU. torch.compile (Inductor) fuses them into a few generated Triton kernels and runs the backward as
one compiled graph too. Compiling needs Triton and a C compiler at run time; where either is missing, or the
compiler rejects the function, `CompiledFunction` warns once and runs the same function eagerly from then on.
"""

from __future__ import annotations

import warnings
from typing import Callable, Optional

import torch

COMPILE_MODES = ("default", "reduce-overhead", "max-autotune-no-cudagraphs")


class CompiledFunction:
    """`fn`, through torch.compile in `mode` (None: eager), falling back to eager if compiling fails.

    Args:
        fn: the function; its eager result is the reference (tests hold the compiled one to it).
        mode: torch.compile's mode ("default", "reduce-overhead" = with CUDA graphs, ...) or None for eager.
        backend: torch.compile's backend ("inductor"; "aot_eager" traces and partitions without generating code).
        name: what the warning calls it.

    Shapes are static (`dynamic=False`): callers pad what varies to a few sizes. A failure can only be caught where
    it is raised, in the call (tracing, and compiling the forward); a failure compiling the backward surfaces in
    `backward()`.

    With "reduce-overhead" the forward and backward replay as CUDA graphs, whose outputs live in the graphs' memory
    and are overwritten by the next replay: each call starts a new step (`cudagraph_mark_step_begin`) and returns
    clones of the tensor outputs, so that what a caller keeps (nerfstudio keeps the losses for logging until the
    next step) stays valid. The clones cost one tiny copy per output and pass gradients through unchanged. The
    backward graph's outputs live there too, and autograd installs them as the parameters' ``.grad`` when those are
    None: before each replay the gradients left on the parameters of the function's ``nn.Module`` arguments are
    replaced by copies, so that accumulating over steps (no ``zero_grad`` in between, nerfstudio's gradient
    accumulation) adds to valid tensors (pytorch/pytorch#169545). Training that sets them to None each step pays
    nothing for it.
    """

    def __init__(self, fn: Callable, mode: Optional[str], backend: str = "inductor", name: str = "") -> None:
        self.fn = fn
        self.name = name or getattr(fn, "__name__", "function")
        self.mode = mode
        self._compiled: Optional[Callable] = None
        if mode is not None:
            if mode not in COMPILE_MODES:
                raise ValueError(f"compile mode {mode!r} is unknown; use one of {', '.join(COMPILE_MODES)} or None")
            options = {} if mode == "default" else {"mode": mode}
            self._compiled = torch.compile(fn, backend=backend, dynamic=False, **options)

    @property
    def compiled(self) -> bool:
        """Whether calls still go through the compiled function."""
        return self._compiled is not None

    def __call__(self, *args, **kwargs):
        if self._compiled is None:
            return self.fn(*args, **kwargs)
        try:
            if self.mode != "reduce-overhead":
                return self._compiled(*args, **kwargs)
            _copy_kept_gradients(args, kwargs)
            torch.compiler.cudagraph_mark_step_begin()
            return _cloned(self._compiled(*args, **kwargs))
        except Exception as error:  # noqa: BLE001 - any compiler failure: the eager function is the same function
            result = self.fn(*args, **kwargs)  # an error of the function itself is raised here, as without compile
            warnings.warn(
                f"torch.compile of {self.name} failed ({type(error).__name__}: {str(error)[:300]}); running it "
                "eagerly from now on",
                stacklevel=2,
            )
            self._compiled, self.mode = None, None
            return result


def _cloned(outputs):
    """Tensors (also inside tuples and lists) cloned, anything else as it is."""
    if isinstance(outputs, torch.Tensor):
        return outputs.clone()
    if isinstance(outputs, (tuple, list)):
        return type(outputs)(_cloned(o) for o in outputs)
    return outputs


def _copy_kept_gradients(args, kwargs) -> None:
    """The gradients on the parameters of the module arguments replaced by copies (they may be a previous replay's
    outputs, which the next replay overwrites)."""
    for value in (*args, *kwargs.values()):
        if isinstance(value, torch.nn.Module):
            for parameter in value.parameters():
                if parameter.grad is not None:
                    parameter.grad = parameter.grad.clone()
