"""nerfstudio's uninstalled-method stubs with the plugin's frame check (utils/nerfstudio_startup.py): registration
builds them without `inspect.stack()`, and a stub made anywhere else still runs nerfstudio's install prompt."""

from __future__ import annotations

import inspect

import pytest

import ilov3splat_ns.ilov3splat_config  # noqa: F401  (installs the check, as nerfstudio's method discovery does)
from ilov3splat_ns.utils.nerfstudio_startup import check_stub_caller_by_frame

external_methods = pytest.importorskip("nerfstudio.configs.external_methods")


def test_registration_builds_every_stub_without_inspect_stack(monkeypatch):
    def no_stack(*args, **kwargs):
        raise AssertionError("inspect.stack() called while registering the stubs")

    monkeypatch.setattr(inspect, "stack", no_stack)
    configs, descriptions = external_methods.get_external_methods()
    assert len(configs) == sum(len(m.configurations) for m in external_methods.external_methods) >= 20
    assert set(configs) == set(descriptions)
    assert check_stub_caller_by_frame()  # installed once; asking again changes nothing


def test_a_stub_chosen_on_the_command_line_still_prompts(monkeypatch, capsys):
    """Built outside get_external_methods (ns-train choosing an uninstalled method): nerfstudio's __post_init__
    prints the instructions, asks, and exits 0 when the user declines."""
    asked = []
    monkeypatch.setattr(external_methods.Confirm, "ask", lambda *a, **k: asked.append(a) or False)
    method = external_methods.ExternalMethod("INSTALL-ME: pip install x", [("x", "x")], pip_package="x")
    with pytest.raises(SystemExit) as exited:
        external_methods.ExternalMethodDummyTrainerConfig(method_name="x", method=method)
    assert exited.value.code == 0 and len(asked) == 1
    assert "INSTALL-ME" in capsys.readouterr().out
