"""Test doubles shared by the test modules."""

from types import SimpleNamespace

import numpy as np


class FakeDetector:
    """The detector protocol's ``score_batch`` with constant scores: every cloud scores 0.1
    and every point ``point_score``; ``short_by`` points fewer than asked for, and a
    ``RuntimeError("detector fault")`` on call number ``fail_on`` (1-based; 0: never);
    ``point_logit``, where given, is every point's ``point_logits``."""

    threshold = 0.5

    def __init__(
        self,
        point_score: float = 0.05,
        short_by: int = 0,
        fail_on: int = 0,
        point_logit: float | None = None,
    ) -> None:
        self.point_score, self.short_by, self.fail_on = point_score, short_by, fail_on
        self.point_logit = point_logit
        self.calls = 0

    def score_batch(self, clouds):
        self.calls += 1
        if self.calls == self.fail_on:
            raise RuntimeError("detector fault")
        results = []
        for cloud in clouds:
            result = SimpleNamespace(
                score=0.1,
                is_damaged=False,
                point_scores=np.full(len(cloud) - self.short_by, self.point_score),
            )
            if self.point_logit is not None:
                result.point_logits = np.full(len(cloud) - self.short_by, self.point_logit)
            results.append(result)
        return results
