"""Every float field of every config dataclass refuses inf, -inf and NaN, naming the field."""

import dataclasses
import math

import pytest

from agents.rl import TrainConfig as RLTrainConfig
from detector.model import PointNetConfig
from detector.patch_model import PatchAEConfig
from detector.patches import PatchConfig
from detector.point_head import PointHeadConfig
from detector.scoring import ModelConfig, ScoringConfig
from detector.train import TrainConfig
from experiments.thesis.reproduce import ThesisConfig
from experiments.thesis.simple_objects import SimpleObjectsConfig
from inspect_env.captures import CaptureConfig
from inspect_env.damage import DamageConfig, TierSpec
from inspect_env.env.config import InspectStationConfig
from inspect_env.env.evidence import EvidenceConfig
from inspect_env.kinematics import IKConfig
from inspect_env.lidar import LidarConfig
from inspect_env.render import CameraView

CONFIGS = {  # class: keyword arguments of a valid instance
    LidarConfig: {},
    TierSpec: {"radius_range": (0.1, 0.2), "max_depth": 0.05},
    DamageConfig: {},
    CaptureConfig: {},
    IKConfig: {},
    SimpleObjectsConfig: {},
    ThesisConfig: {},
    CameraView: {"lookat": (0.0, 0.0, 0.0), "distance": 5.0},
    PointNetConfig: {},
    PatchAEConfig: {},
    PatchConfig: {},
    PointHeadConfig: {},
    ScoringConfig: {},
    ModelConfig: {},
    TrainConfig: {},
    RLTrainConfig: {},
    InspectStationConfig: {"detector": "oracle"},
    EvidenceConfig: {"cell_threshold": 1.0, "detection_evidence": 4.0},
}


def _float_fields():
    for cls, valid in CONFIGS.items():
        cls(**valid)
        for f in dataclasses.fields(cls):
            if "float" in str(f.type):
                yield pytest.param(cls, valid, f.name, id=f"{cls.__name__}.{f.name}")


@pytest.mark.parametrize(("cls", "valid", "name"), list(_float_fields()))
@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan, "big"])
def test_non_finite_float_fields_are_refused_naming_the_field(cls, valid, name, bad):
    value = getattr(cls(**valid), name)
    if isinstance(value, tuple):
        bad = (*value[:-1], bad)
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{name}\b"):
        cls(**{**valid, name: bad})
