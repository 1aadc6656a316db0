"""What a text query keeps: the selection settings (docs/method.md §6), without torch, so that what only reads
them (the benchmark's scene configs and its job processes) starts without importing torch."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Type

from ilov3splat_ns.errors import Ilov3SplatError


class RelevancyInputError(Ilov3SplatError):
    """The relevancy / selection functions received tensors of the wrong shape."""


@dataclass
class SelectionConfig:
    """Which clusters a text query keeps (docs/method.md §6): the one set of selection settings that
    `ilov3splat-query`, the evaluation, the viewer's sliders and the object map's manifest all start from."""

    threshold: float = 0.85
    """Keep clusters with mean relevancy >= threshold (absolute) or >= threshold x the best (relative)."""
    threshold_mode: Literal["relative", "absolute"] = "relative"
    """How threshold is read (the authors' settings: relative, with the threshold above)."""
    min_score: float = 0.55
    """Clusters below this mean relevancy never match (0.5 is a tie with the canonical negatives "object", ...; on
    the oracle unrelated queries score below 0.1), so a query about something absent returns nothing."""
    score_level: Literal["instance", "semantic"] = "instance"
    """Score instances, or stage-1 clusters returning all their instances (the paper's order)."""

    def check(self, error: Type[Exception] = RelevancyInputError, prefix: str = "--") -> "SelectionConfig":
        """Raise `error` naming the flag (`prefix` + field) of the first setting out of range; returns self."""
        for name in ("threshold", "min_score"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or not 0.0 <= value <= 1.0:
                raise error(f"{prefix}{name.replace('_', '-')} {value}: must be a number in [0, 1]")
        if self.threshold_mode not in ("relative", "absolute"):
            raise error(f"{prefix}threshold-mode {self.threshold_mode}: must be relative or absolute")
        if self.score_level not in ("instance", "semantic"):
            raise error(f"{prefix}score-level {self.score_level}: must be instance or semantic")
        return self

    def manifest(self) -> dict:
        """The settings an exported object map records as its query defaults (docs/object_map.md)."""
        return {"threshold": self.threshold, "threshold_mode": self.threshold_mode, "min_score": self.min_score}
