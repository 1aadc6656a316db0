"""About five seconds off every `ns-*` command: nerfstudio's uninstalled-method stubs checked without
`inspect.stack()`.

`nerfstudio.configs.method_configs` registers a stub (`ExternalMethodDummyTrainerConfig`) for each of 26
installable methods. The stub's `__post_init__` asks `inspect.stack()[2].function == "get_external_methods"` to
tell method registration (return) from a user choosing that method on the command line (print the install
instructions). `inspect.stack()` reads the source line of every frame on the stack and, for each, searches
`sys.modules` for the file's module, which torch's compiler modules make long: 26 such calls at every ns-train,
ns-eval, ns-viewer and ns-render start (`ns-train ilov3splat --help`: 19.3 s before, 14.6 s after, one core here).
The same question asked of the frame object alone (`sys._getframe(2).f_code.co_name`) costs microseconds.
nerfstudio's method list imports this plugin's entry point (discover_methods) before it builds the stubs, so
importing `ilov3splat_ns.ilov3splat_config` installs the check in time.

Only the registration case is answered here; any other construction (the CLI's) calls nerfstudio's own
`__post_init__` unchanged, so its install prompt behaves as before.
"""

from __future__ import annotations

import sys

_MARK = "_ilov3splat_frame_check"


def check_stub_caller_by_frame() -> bool:
    """Give nerfstudio's external-method stub a frame-object caller check; True if installed now or before. A
    nerfstudio without the stub (or whose stub is already replaced) is left alone: False."""
    try:
        from nerfstudio.configs.external_methods import ExternalMethodDummyTrainerConfig
    except ImportError:
        return False
    original = ExternalMethodDummyTrainerConfig.__post_init__
    if getattr(original, _MARK, False):
        return True

    def __post_init__(self) -> None:
        # frame 0: this function, 1: the dataclass __init__, 2: its caller (nerfstudio's own check, by frame)
        if sys._getframe(2).f_code.co_name == "get_external_methods":
            return
        original(self)

    setattr(__post_init__, _MARK, True)
    __post_init__.__doc__ = original.__doc__
    ExternalMethodDummyTrainerConfig.__post_init__ = __post_init__
    return True
