"""How many CPU threads torch uses, and how its OpenMP threads wait: CPU runs that survive a busy machine.

Two torch processes with 2 threads each on 2 cores stall each other many times over: OpenMP's default is to spin
at every barrier, so a thread whose partner was descheduled burns its time slice waiting. Two things fix it:

- a passive wait policy (`OMP_WAIT_POLICY=PASSIVE`): a waiting thread sleeps instead of spinning. The OpenMP
  runtime reads it once, when torch loads it, so it must be in the environment before `import torch`: the package's
  `__init__` sets it (as a default) for our console scripts, the demo passes it to its subprocesses;
- threads from the cores this process may actually use (`os.sched_getaffinity`, not `os.cpu_count`) minus the ones
  other processes keep busy (the 1-minute load average), at least 1.

An explicit choice always wins: `OMP_NUM_THREADS` / `OMP_WAIT_POLICY` in the environment, or `--threads`.
"""

from __future__ import annotations

import math
import os
from typing import Dict, Mapping, MutableMapping, Optional

WAIT_POLICY = "PASSIVE"
"""OpenMP wait policy set unless the environment names one."""


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity, e.g. a container's or taskset's share), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def busy_cores() -> float:
    """Cores other processes keep busy: the 1-minute load average (0 where the system does not report one)."""
    try:
        return max(0.0, os.getloadavg()[0])
    except (AttributeError, OSError):
        return 0.0


def choose_num_threads(
    requested: Optional[int] = None, cores: Optional[int] = None, load: Optional[float] = None
) -> int:
    """torch's intra-op thread count.

    Args:
        requested: an explicit count (`--threads`); 0 or None chooses from `cores` and `load`.
        cores: available cores (default: `available_cores()`).
        load: cores busy with other work (default: `busy_cores()`).

    Returns:
        `requested` if given, else the idle cores `cores - load` rounded half up, between 1 and `cores`.
    """
    if requested:
        return int(requested)
    cores = available_cores() if cores is None else int(cores)
    load = busy_cores() if load is None else float(load)
    return int(min(cores, max(1, math.floor(cores - load + 0.5))))


def set_wait_policy_default(env: MutableMapping[str, str] = os.environ) -> None:
    """Default `OMP_WAIT_POLICY` to passive in `env` (effective for a process that has not loaded OpenMP yet)."""
    env.setdefault("OMP_WAIT_POLICY", WAIT_POLICY)


def thread_env(threads: Optional[int] = None, env: Optional[Mapping[str, str]] = None) -> Dict[str, str]:
    """The environment for a torch subprocess: `env` (default: ours) with the wait policy and thread count set.

    An `OMP_NUM_THREADS` already in `env` is kept unless `threads` is given explicitly.
    """
    result = dict(os.environ if env is None else env)
    set_wait_policy_default(result)
    if threads or "OMP_NUM_THREADS" not in result:
        result["OMP_NUM_THREADS"] = str(choose_num_threads(threads))
    return result


def apply_thread_policy(threads: Optional[int] = None) -> int:
    """Set torch's intra-op threads in this process (`OMP_NUM_THREADS` kept unless `threads` is given); returns
    the count. Before torch is imported this only sets `OMP_NUM_THREADS` (and the wait policy), which torch reads
    when it loads: a console script that never needs torch does not pay its ~2.5 s import."""
    import sys

    if not threads and os.environ.get("OMP_NUM_THREADS", "").isdigit():
        count = int(os.environ["OMP_NUM_THREADS"])
    else:
        count = choose_num_threads(threads)
    torch = sys.modules.get("torch")
    if torch is None:
        set_wait_policy_default()
        if count > 0:
            os.environ["OMP_NUM_THREADS"] = str(count)
        return count
    if count > 0 and torch.get_num_threads() != count:
        torch.set_num_threads(count)
    return torch.get_num_threads()
