"""Ilov3Splat for Nerfstudio: instance-level, open-vocabulary 3D scene understanding on Gaussian Splatting."""

from ilov3splat_ns.utils.quiet import quiet_third_party_notices
from ilov3splat_ns.utils.threads import set_wait_policy_default

__version__ = "0.1.0"

# Before anything imports torch (our console scripts import this package first): OpenMP reads its wait policy once,
# when torch loads it (docs/performance.md, "CPU threads on a busy machine").
set_wait_policy_default()
quiet_third_party_notices()
