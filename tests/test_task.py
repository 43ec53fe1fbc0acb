"""The task's bookkeeping (inspect_env.env.task.FindingTally): each site found once, each
detection judged once, both rules tracked side by side."""

from types import SimpleNamespace

import numpy as np

from inspect_env.env.task import FindingTally


def _sites():
    return [
        SimpleNamespace(center_world=np.array([0.0, 0.0, 0.0]), radius=0.1),
        SimpleNamespace(center_world=np.array([1.0, 0.0, 0.0]), radius=0.1),
    ]


def test_map_rule_judges_a_detection_once_and_finds_a_site_once():
    tally = FindingTally(_sites(), match_tolerance=0.05, min_site_returns=2)
    # detection 7 on site 0, detection 8 on nothing
    verdict = tally.judge_map([7, 8], np.array([[0.12, 0, 0], [5.0, 0, 0]]))
    assert verdict.found == ((0, 0),)
    assert verdict.false_alarms == (1,)
    # the same detections again, and a second one on site 0: nothing new
    again = tally.judge_map([7, 8, 9], np.array([[0.0, 0, 0], [5.0, 0, 0], [0.01, 0, 0]]))
    assert again.found == () and again.false_alarms == ()
    # a detection judged a false alarm that grows onto site 1 finds it, the alarm stays paid
    grown = tally.judge_map([8], np.array([[1.0, 0, 0]]))
    assert grown.found == ((1, 0),) and grown.false_alarms == ()
    assert tally.found["map"] == {0, 1} and tally.false_alarms["map"] == 1
    assert tally.all_found("map") and not tally.all_found("segment")


def test_segment_rule_counts_new_sites_and_false_alarms():
    tally = FindingTally(_sites(), match_tolerance=0.05, min_site_returns=2)
    assert tally.judge_segment(np.array([0, 0, -1]), flagged=True).found == (0,)
    assert tally.judge_segment(np.array([0, 0, 1]), flagged=True).found == ()  # 0 already, 1 short
    assert tally.judge_segment(np.array([1, 1]), flagged=False).found == ()  # not flagged
    assert tally.judge_segment(np.array([-1, -1]), flagged=True).false_alarm
    assert tally.found["segment"] == {0} and tally.false_alarms["segment"] == 1
    assert tally.found["map"] == set()


def test_no_sites_never_all_found():
    tally = FindingTally([], match_tolerance=0.05, min_site_returns=2)
    assert not tally.all_found("map")
    assert tally.judge_map([1], np.array([[0.0, 0, 0]])).false_alarms == (0,)
