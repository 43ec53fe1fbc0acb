"""One home per concept: the shared vocabulary is one set of objects, and the detector's
labelling rule is checked against the env's finding rule."""

import warnings

import pytest

import detector.dataset
from detector.constants import DAMAGE_TIERS, LABEL_MAP, MIN_POINTS, SHAPES, TIER_CODES
from inspect_env import damage, shapes
from inspect_env.captures import CaptureConfig
from inspect_env.env.config import InspectStationConfig
from inspect_env.env.detectors import (
    MIN_DETECTOR_POINTS,
    labelling_min_damage_points,
    resolve_detector,
)
from tests.fakes import FakeDetector


def test_shapes_and_tiers_have_one_home():
    assert shapes.SHAPES is SHAPES
    assert detector.dataset.LABELS is SHAPES
    assert detector.dataset.TIERS is TIER_CODES and TIER_CODES == ("none", *DAMAGE_TIERS)
    assert detector.dataset.LABEL_MAP == dict(LABEL_MAP)
    assert tuple(damage.TIERS) == DAMAGE_TIERS
    assert CaptureConfig().tiers == DAMAGE_TIERS


def test_minimum_points_and_labelling_rule_have_one_home():
    from detector.scoring import MIN_POINTS as SCORING_MIN_POINTS

    assert MIN_DETECTOR_POINTS == SCORING_MIN_POINTS == MIN_POINTS
    assert CaptureConfig().min_damage_points == InspectStationConfig().min_site_returns


def _trained_on(min_damage_points):
    fake = FakeDetector()
    fake.metadata = {"data_meta": {"generator": {"min_damage_points": min_damage_points}}}
    return fake


def test_a_detector_labelled_by_another_rule_is_warned_about_with_both_values():
    with pytest.warns(UserWarning, match=r"min_damage_points=5.*min_site_returns=10"):
        resolve_detector(_trained_on(5), 10, 0.003, 4.0)


def test_a_matching_or_unrecorded_labelling_rule_is_silent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resolve_detector(_trained_on(10), 10, 0.003, 4.0)
        resolve_detector(FakeDetector(), 10, 0.003, 4.0)
    assert labelling_min_damage_points({"data_meta": {"generator": {"name": "x"}}}) is None
    assert labelling_min_damage_points(None) is None
