"""A second look before a detection is reported: its fused cloud judged again.

The evidence map reports a cluster once its cells' evidence is strong enough, evidence that
the learned detector gave each scan alone. With a second look
(``InspectStationConfig.second_look``) the env cuts out, for a cluster the map is about to
report, every return the episode's scans put on its component within ``radius`` of its
centre (the scan log's fused cloud, as ``env.unwrapped.rescore`` gives it), scores that cloud
with a detector trained on such clouds (the shipped ``assets/detector/fused.pt``, trained on
``python -m agents.fused_captures`` captures; model card ``assets/detector/README.md``),
and reports the cluster from the first scan that cloud's score reaches ``threshold``; it
stays reported after. Until then the cluster is a candidate with its id kept; it is looked
at again only once its fused cloud has changed. A cluster with fewer returns around it than
the detector needs is reported as the map says (there is nothing to look at).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from detector.constants import MIN_POINTS
from detector.validation import check_real
from inspect_env.env.evidence import Detection
from inspect_env.env.fused_cloud import ScanLog

if TYPE_CHECKING:
    from detector.scoring import Detector


@dataclass
class SecondLook:
    """The map's verifier (:attr:`inspect_env.env.evidence.EvidenceMap.verifier`)."""

    model: Detector
    threshold: float
    scan_log: ScanLog
    radius: float = 0.3
    looks: int = 0
    """Fused clouds scored so far."""
    _rejected: dict[int, tuple[int, tuple[float, ...]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_real("SecondLook", "threshold", self.threshold)
        check_real("SecondLook", "radius", self.radius, positive=True)

    def __call__(self, detection: Detection) -> bool:
        """Whether ``detection`` may be reported (see the module docstring)."""
        cloud = self.scan_log.local_cloud(
            detection.center_world, detection.component_id, self.radius
        )
        if len(cloud) < MIN_POINTS:
            return True
        key = (len(cloud), tuple(round(float(x), 3) for x in detection.center_world))
        if self._rejected.get(detection.id) == key:
            return False
        self.looks += 1
        if cloud.score(self.model).score >= self.threshold:
            return True
        self._rejected[detection.id] = key
        return False
