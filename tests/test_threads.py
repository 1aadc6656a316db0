"""The CPU thread policy (utils/threads): thread counts from the idle cores, passive OpenMP waiting set early."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from ilov3splat_ns.utils.threads import available_cores, choose_num_threads, thread_env


@pytest.mark.parametrize(
    "cores, load, expected",
    [(2, 0.0, 2), (2, 0.4, 2), (2, 0.6, 1), (2, 1.0, 1), (2, 9.7, 1), (16, 3.2, 13), (16, 0.0, 16), (1, 0.0, 1)],
)
def test_threads_are_the_idle_cores(cores, load, expected) -> None:
    assert choose_num_threads(cores=cores, load=load) == expected


def test_explicit_threads_win() -> None:
    assert choose_num_threads(3, cores=2, load=5.0) == 3
    assert thread_env(3, {"OMP_NUM_THREADS": "1"})["OMP_NUM_THREADS"] == "3"
    assert thread_env(None, {"OMP_NUM_THREADS": "1"})["OMP_NUM_THREADS"] == "1"  # the user's choice is kept
    assert thread_env(None, {"OMP_WAIT_POLICY": "ACTIVE"})["OMP_WAIT_POLICY"] == "ACTIVE"
    env = thread_env(None, {})
    assert env["OMP_WAIT_POLICY"] == "PASSIVE" and 1 <= int(env["OMP_NUM_THREADS"]) <= available_cores()


def test_available_cores_follow_the_affinity() -> None:
    assert available_cores() == len(os.sched_getaffinity(0))


@pytest.mark.slow
def test_console_scripts_set_the_wait_policy_before_torch_loads() -> None:
    # A console script imports the package first; torch (and its OpenMP runtime) comes later.
    # Then the thread policy without torch (a script that never needs it does not import it), which torch follows
    # when it loads.
    code = (
        "import os, sys; import ilov3splat_ns.utils.cli; "
        "print(os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules); "
        "from ilov3splat_ns.utils.threads import apply_thread_policy; "
        "print(apply_thread_policy(1), 'torch' in sys.modules, os.environ['OMP_NUM_THREADS']); "
        "import torch; print(torch.get_num_threads(), apply_thread_policy(2), torch.get_num_threads())"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.split() == ["PASSIVE", "False", "1", "False", "1", "1", "2", "2"]
