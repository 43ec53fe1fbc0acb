"""``--device auto|cpu|cuda``: the choice, its errors, and identical results on the CPU."""

import numpy as np
import pytest
import torch

import detector
from detector.__main__ import main
from detector.checkpoint import save_detector
from detector.dataset import write_dataset
from detector.device import resolve_device
from detector.scoring import Detector, DetectorNet
from detector.train import TrainConfig, train
from tests.test_detector import TINY, records, skin

pytestmark = pytest.mark.usefixtures("torch_one_thread")

no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")


def test_auto_is_cuda_where_torch_sees_a_gpu_else_the_cpu():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert resolve_device("cpu").type == "cpu"


@no_gpu
def test_cuda_without_a_gpu_is_a_clear_error():
    with pytest.raises(ValueError, match="TrainConfig.device is 'cuda' but torch sees no CUDA"):
        TrainConfig(device="cuda")
    with pytest.raises(ValueError, match="device is 'cuda' but torch sees no CUDA GPU"):
        Detector(DetectorNet(TINY), threshold=0.5).to("cuda")


def test_an_unknown_device_names_the_field_and_the_choices():
    with pytest.raises(ValueError, match="TrainConfig.device is 'gpu'; allowed: auto, cpu, cuda"):
        TrainConfig(device="gpu")


@no_gpu
def test_cpu_and_auto_score_identically(tmp_path):
    torch.manual_seed(0)
    path = save_detector(tmp_path / "det.pt", Detector(DetectorNet(TINY), threshold=0.5), {})
    clouds = [skin(np.random.default_rng(i), n=300 + 50 * i, dent=0.02)[0] for i in range(3)]
    on_cpu = detector.load(path, device="cpu").score_batch(clouds)
    on_auto = detector.load(path, device="auto").score_batch(clouds)
    for a, b in zip(on_cpu, on_auto, strict=True):
        assert a.score == b.score and a.label == b.label
        np.testing.assert_array_equal(a.point_scores, b.point_scores)


@no_gpu
def test_cpu_and_auto_train_identically(tmp_path):
    data = tmp_path / "data"
    write_dataset(
        data,
        records(np.random.default_rng(8), 24, 0.25),
        generator={"name": "skins"},
        seed=0,
        sources=["synthetic"],
    )
    weights = {}
    for device in ("cpu", "auto"):
        config = TrainConfig(epochs=1, batch_size=8, device=device)
        best = train(data, tmp_path / device, TINY, config, show_progress=False)
        weights[device] = detector.load(best, device="cpu").net.state_dict()
    for name, tensor in weights["cpu"].items():
        assert torch.equal(tensor, weights["auto"][name]), name


@no_gpu
def test_the_commands_refuse_cuda_without_a_gpu(tmp_path, capsys):
    assert main(["bench", "--device", "cuda", "--points", "64"]) == 2
    assert "torch sees no CUDA GPU" in capsys.readouterr().err


def test_the_env_config_checks_its_detector_device():
    from inspect_env.env.config import InspectStationConfig

    with pytest.raises(ValueError, match="InspectStationConfig.detector_device is 'tpu'"):
        InspectStationConfig(detector_device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="InspectStationConfig.detector_device is 'cuda'"):
            InspectStationConfig(detector_device="cuda")


def test_the_env_loads_its_learned_detector_on_the_device_asked_for(tmp_path):
    from inspect_env.env.detectors import resolve_detector

    torch.manual_seed(0)
    path = save_detector(tmp_path / "det.pt", Detector(DetectorNet(TINY), threshold=0.5), {})
    adapter = resolve_detector(str(path), 10, 0.0015, 4.0, device="cpu")
    assert adapter.model.device.type == "cpu"
