"""User errors and bugs are told apart: a user error is one line and exit 2, a bug keeps its traceback, adds one line
asking for a report and exits 1."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import torch

from ilov3splat_ns.errors import Ilov3SplatError, InternalError
from ilov3splat_ns.fields.decoders import DecoderInputError
from ilov3splat_ns.kernels.lattice import LatticeError
from ilov3splat_ns.kernels.reference_rasterizer import RasterizationInputError
from ilov3splat_ns.losses import LossInputError, dino_loss
from ilov3splat_ns.utils.cli import REPORT_LINE

SCRIPT = textwrap.dedent(
    """
    import sys
    from dataclasses import dataclass
    from ilov3splat_ns.errors import Ilov3SplatError, InternalError
    from ilov3splat_ns.utils.cli import run_cli

    @dataclass
    class Config:
        kind: str = "user"

    def main(config):
        if config.kind == "user":
            raise Ilov3SplatError("--data scene: no transforms.json; pass the scene folder")
        if config.kind == "internal":
            raise InternalError("means must be [N, 3], got (4, 2)")
        if config.kind == "other":
            {}["missing"]
        print("ok")

    run_cli(main, Config, sys.argv[1:])
    """
)


def _run(kind: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SCRIPT, "--kind", kind], capture_output=True, text=True)


@pytest.mark.slow
def test_user_error_is_one_line_and_exit_2() -> None:
    result = _run("user")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: --data scene: no transforms.json; pass the scene folder"]


@pytest.mark.parametrize("kind,last", [("internal", "InternalError: means must be [N, 3], got (4, 2)"),
                                       ("other", "KeyError: 'missing'")])  # fmt: skip
@pytest.mark.slow
def test_a_bug_keeps_its_traceback_and_asks_for_a_report(kind: str, last: str) -> None:
    result = _run(kind)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1
    assert lines[0] == "Traceback (most recent call last):" and lines[-2].endswith(last) and lines[-1] == REPORT_LINE
    assert not any(line.startswith("error:") for line in lines)


def test_shape_checks_between_our_own_functions_are_internal_errors() -> None:
    for cls in (RasterizationInputError, LatticeError, DecoderInputError, LossInputError):
        assert issubclass(cls, InternalError) and not issubclass(cls, Ilov3SplatError), cls
    # Called from Python they stay ValueErrors, as any bad argument.
    with pytest.raises(ValueError, match="shape"):
        dino_loss(torch.zeros(3, 2), torch.zeros(3, 4))
