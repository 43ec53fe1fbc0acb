"""PointNet model, normalisation and checkpoints: shapes, invariances, round trips, learning."""

import io
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from detector.chamfer import chamfer_distance
from detector.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    weights_sha256,
)
from detector.model import (
    LABEL_MAP,
    LABELS,
    PointNet,
    PointNetConfig,
    normalize_cloud,
    normalize_clouds,
)

SMALL = {"base_width": 8, "n_points": 64}


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _model(seed: int = 0, **overrides) -> PointNet:
    torch.manual_seed(seed)
    return PointNet(PointNetConfig(**{**SMALL, **overrides}))


def _clouds(seed: int, b: int, n: int) -> torch.Tensor:
    return torch.randn(b, n, 3, generator=torch.Generator().manual_seed(seed))


def _settle_batchnorm(model: PointNet) -> PointNet:
    """A few training-mode passes so the running statistics are not the identity."""
    model.train()
    with torch.no_grad():
        for i in range(3):
            model(_clouds(100 + i, 6, 90) * 0.7 + 0.2)
    return model.eval()


def test_labels():
    assert LABELS == ("cone", "cube", "cylinder", "pyramid")
    assert dict(LABEL_MAP) == {"cone": 0, "cube": 1, "cylinder": 2, "pyramid": 3}
    with pytest.raises(TypeError):
        LABEL_MAP["sphere"] = 4  # type: ignore[index]


@pytest.mark.parametrize("decoder", [True, False])
@pytest.mark.parametrize("use_tnet", [False, True])
@pytest.mark.parametrize("training", [True, False])
def test_output_shapes(decoder, use_tnet, training):
    model = _model(decoder=decoder, use_tnet=use_tnet, n_classes=3)
    model.train(training)
    out = model(_clouds(0, 4, 100))  # N = 100 != n_points = 64
    assert out.logits.shape == (4, 3)
    assert out.global_feature.shape == (4, 16 * 8)
    assert out.regularizer.shape == ()
    if decoder:
        assert out.reconstruction is not None
        assert out.reconstruction.shape == (4, 64, 3)
    else:
        assert out.reconstruction is None
        assert model.decoder is None
    out.logits.sum().backward()  # differentiable in both modes


def test_default_widths_follow_the_thesis():
    cfg = PointNetConfig()
    assert cfg.conv_widths == (32, 32, 32, 64, 512)
    assert cfg.classifier_widths == (256, 128)
    assert cfg.decoder_widths == (512, 512)


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"use_tnet": True},
        {"use_tnet": True, "activation": "tanh", "decoder": False},
        {"classifier_multiples": (), "decoder_multiples": ()},
    ],
)
def test_eval_fast_path_matches_layer_stack(overrides):
    model = _settle_batchnorm(_model(**overrides))
    for n in (50, 9000):  # one block per cloud chunk, and several point blocks per cloud
        x = _clouds(1, 3, n)
        with torch.no_grad():
            fast, ref = model(x), model._forward_reference(x)
        torch.testing.assert_close(fast.logits, ref.logits, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(fast.global_feature, ref.global_feature, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(fast.regularizer, ref.regularizer)
        if ref.reconstruction is not None:
            torch.testing.assert_close(
                fast.reconstruction, ref.reconstruction, rtol=1e-5, atol=1e-5
            )


@pytest.mark.parametrize("use_tnet", [False, True])
def test_permutation_invariance(use_tnet):
    model = _settle_batchnorm(_model(use_tnet=use_tnet))
    x = _clouds(2, 3, 200)
    perm = torch.randperm(200, generator=torch.Generator().manual_seed(0))
    a, b = model.predict(x), model.predict(x[:, perm])
    torch.testing.assert_close(a.logits, b.logits, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a.global_feature, b.global_feature, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a.reconstruction, b.reconstruction, rtol=1e-5, atol=1e-6)


def test_tnet_regularizer():
    plain = _model()
    assert plain.predict(_clouds(3, 2, 50)).regularizer.item() == 0.0
    model = _model(use_tnet=True)
    x = _clouds(3, 4, 50)
    for training in (True, False):
        model.train(training)
        out = model(x)
        assert out.regularizer.item() == pytest.approx(0.0, abs=1e-10)  # identity at init
    assert model.input_tnet is not None and model.feature_tnet is not None
    with torch.no_grad():
        model.input_tnet.out.bias.mul_(1.5)  # a scaled transform is not orthogonal
    reg = model.predict(x).regularizer.item()
    # ||I - (1.5 I)(1.5 I)^T||_F^2 = 3 * 1.25**2 per cloud, times tnet_reg.
    assert reg == pytest.approx(0.001 * 3 * 1.25**2, rel=1e-5)
    with torch.no_grad():
        model.feature_tnet.out.weight.normal_(0, 0.1)
    assert model.predict(x).regularizer.item() > reg


def test_predict_accepts_numpy_and_restores_mode():
    model = _model()
    model.train()
    cloud = np.random.default_rng(0).normal(size=(80, 3))  # float64, one cloud
    out = model.predict(cloud)
    assert model.training
    assert out.logits.shape == (1, 4) and not out.logits.requires_grad
    model.eval()
    torch.testing.assert_close(out.logits, model(torch.as_tensor(cloud[None]).float()).logits)


def test_deterministic_under_seed():
    a = _model(seed=3).predict(_clouds(4, 2, 70))
    b = _model(seed=3).predict(_clouds(4, 2, 70))
    assert torch.equal(a.logits, b.logits) and torch.equal(a.reconstruction, b.reconstruction)


def test_bad_input():
    model = _model()
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        model(torch.zeros(2, 10, 2))
    with pytest.raises(ValueError, match="N >= 1"):
        model(torch.zeros(2, 0, 3))
    with pytest.raises(ValueError, match="floating point"):
        model(torch.zeros(2, 10, 3, dtype=torch.int64))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("n_points", 0),
        ("n_points", 2.5),
        ("base_width", -1),
        ("base_width", True),
        ("n_classes", 1),
        ("use_tnet", 1),
        ("decoder", "yes"),
        ("tnet_reg", -0.1),
        ("dropout", 1.0),
        ("batchnorm_momentum", 0.0),
        ("batchnorm_momentum", 1.5),
        ("activation", "gelu"),
        ("conv_multiples", ()),
        ("conv_multiples", (1, 0, 2)),
        ("classifier_multiples", (8, -4)),
        ("decoder_multiples", "16"),
    ],
)
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"PointNetConfig.{field}"):
        PointNetConfig(**{field: value})


def test_config_tnet_needs_a_layer_after_it():
    PointNetConfig(conv_multiples=(1, 2))
    with pytest.raises(ValueError, match="conv_multiples"):
        PointNetConfig(conv_multiples=(1, 2), use_tnet=True)
    assert PointNetConfig(conv_multiples=[1, 1, 4]).conv_multiples == (1, 1, 4)  # type: ignore[arg-type]


# --- normalisation ------------------------------------------------------------------------


def test_normalize_cloud():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * [3.0, 1.0, 0.5] + [10.0, -2.0, 4.0]
    norm, center, scale = normalize_cloud(pts)
    assert norm.dtype == np.float32 and norm.shape == (500, 3)
    np.testing.assert_allclose(norm.mean(0), 0, atol=1e-6)
    assert np.linalg.norm(norm, axis=1).max() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(norm * scale + center, pts, atol=1e-5)
    with pytest.raises(ValueError, match="coincide"):
        normalize_cloud(np.ones((4, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        normalize_cloud(np.ones((4, 2)))

    batch = torch.as_tensor(np.stack([pts, pts[::-1] * 2]), dtype=torch.float64)
    tnorm, tcenter, tscale = normalize_clouds(batch)
    np.testing.assert_allclose(tnorm[0].numpy(), norm, atol=1e-6)
    np.testing.assert_allclose(tcenter[0].numpy(), center)
    assert tscale[1].item() == pytest.approx(2 * scale)
    mask = torch.ones(2, 500, dtype=torch.bool)
    mask[1, 300:] = False
    padded = batch.clone()
    padded[1, 300:] = 1e6
    mnorm, mcenter, mscale = normalize_clouds(padded, mask)
    ref, _, _ = normalize_clouds(batch[1:, :300])
    torch.testing.assert_close(mnorm[1, :300], ref[0])
    assert torch.all(mnorm[1, 300:] == 0)


# --- checkpoints ----------------------------------------------------------------------------


NORMALIZATION = {"method": "unit_sphere", "n_points": 64}
METADATA = {
    "data": "synthetic spheres and cubes",
    "seed": 0,
    "epochs": 1,
    "metrics": {"accuracy": np.float64(0.5), "history": np.array([1.0, 0.5])},
}


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    model = _settle_batchnorm(_model(use_tnet=True))
    path = save_checkpoint(
        tmp_path / "sub" / "det.pt",
        model,
        model.config,
        label_map=LABEL_MAP,
        normalization=NORMALIZATION,
        threshold=0.25,
        metadata=METADATA,
    )
    assert path == tmp_path / "sub" / "det.pt"
    assert sorted(p.name for p in path.parent.iterdir()) == ["det.pt"]  # no temporary left
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "inspect-detector" and raw["format_version"] == FORMAT_VERSION
    ckpt = load_checkpoint(path)
    assert not ckpt.model.training
    assert ckpt.config == model.config
    assert ckpt.label_map == dict(LABEL_MAP)
    assert ckpt.normalization == NORMALIZATION
    assert ckpt.thresholds == {"default": 0.25} and ckpt.threshold == 0.25
    assert ckpt.metadata["metrics"] == {"accuracy": 0.5, "history": [1.0, 0.5]}
    assert ckpt.metadata["torch_version"] == torch.__version__
    x = _clouds(5, 3, 120)
    a, b = model.predict(x), ckpt.model.predict(x)
    assert torch.equal(a.logits, b.logits)
    assert torch.equal(a.reconstruction, b.reconstruction)
    assert torch.equal(a.global_feature, b.global_feature)

    named = {"mean_plus_std": 0.3, "p75": np.float32(0.2)}
    save_checkpoint(path, model, normalization={}, threshold=named, metadata={})
    assert load_checkpoint(path).thresholds == pytest.approx({"mean_plus_std": 0.3, "p75": 0.2})
    assert load_checkpoint(path).threshold is None


def test_save_rejects_bad_arguments(tmp_path):
    model = _model()
    kw = {"normalization": {}, "metadata": {}}
    with pytest.raises(ValueError, match=r"metadata\['bad'\]"):
        save_checkpoint(tmp_path / "a.pt", model, normalization={}, metadata={"bad": object()})
    with pytest.raises(ValueError, match="label_map"):
        save_checkpoint(tmp_path / "a.pt", model, label_map={"a": 0, "b": 2}, **kw)
    with pytest.raises(ValueError, match="differs"):
        save_checkpoint(tmp_path / "a.pt", model, PointNetConfig(), **kw)
    with pytest.raises(ValueError, match="finite"):
        save_checkpoint(tmp_path / "a.pt", model, threshold=math.nan, **kw)
    assert list(tmp_path.iterdir()) == []


def _valid_payload(tmp_path) -> dict:
    path = save_checkpoint(tmp_path / "ok.pt", _model(), normalization={}, metadata={})
    return torch.load(path, weights_only=True)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_checkpoint(tmp_path / "nope.pt")


def test_corrupt_checkpoints(tmp_path):
    good = save_checkpoint(tmp_path / "ok.pt", _model(), normalization={}, metadata={})
    data = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    noise = tmp_path / "noise.pt"
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    for path in (truncated, noise, empty):
        with pytest.raises(CheckpointError, match=f"{path.name} is corrupt"):
            load_checkpoint(path)


def test_pickled_objects_are_refused(tmp_path):
    payload = _valid_payload(tmp_path)
    payload["metadata"] = {"config": PointNetConfig()}  # a dataclass needs full unpickling
    path = tmp_path / "pickled.pt"
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="incompatible: it stores .*PointNetConfig"):
        load_checkpoint(path)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda p: p.update(format="something-else"), "format marker is 'something-else'"),
        (lambda p: p.pop("format"), "format marker is None"),
        (lambda p: p.update(format_version=FORMAT_VERSION + 1), "newer than the supported"),
        (lambda p: p.update(format_version="1"), "format_version '1'"),
        (lambda p: p.pop("state_dict"), "missing entries"),
        (lambda p: p["config"].update(base_width=16), "state dict does not match the config"),
        (lambda p: p["config"].update(use_tnet=True), "state dict does not match the config"),
        (lambda p: p["config"].update(activation="gelu"), "config rejected"),
        (lambda p: p["config"].update(future_field=1), "config rejected"),
        (lambda p: p.update(label_map={"x": 0}), "label_map"),
    ],
)
def test_incompatible_checkpoints(tmp_path, change, message):
    payload = _valid_payload(tmp_path)
    change(payload)
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = tmp_path / "bad.pt"
    path.write_bytes(buf.getvalue())
    with pytest.raises(CheckpointError, match="is incompatible") as info:
        load_checkpoint(path)
    assert message in str(info.value)


def _overwrite_tensor_bytes(path, tensor: torch.Tensor) -> None:
    """Overwrite a stored tensor's bytes in place, as a bad disk or a bad copy would."""
    data, old = path.read_bytes(), tensor.numpy().tobytes()
    assert data.count(old) == 1
    path.write_bytes(data.replace(old, bytes(len(old))))


def test_overwritten_weight_bytes_fail_the_hash(tmp_path):
    path = save_checkpoint(tmp_path / "det.pt", _model(), normalization={}, metadata={})
    weights = torch.load(path, weights_only=True)["state_dict"]
    name = "decoder.0.linear.weight"
    assert name in weights
    _overwrite_tensor_bytes(path, weights[name])
    with pytest.raises(CheckpointError, match=f"det.pt is corrupt: tensor '{name}' does not"):
        load_checkpoint(path)


def _rewrite(path, change) -> None:
    payload = torch.load(path, weights_only=True)
    change(payload)
    torch.save(payload, path)


def test_non_finite_weights_are_refused_naming_the_tensor(tmp_path):
    path = save_checkpoint(tmp_path / "nan.pt", _model(), normalization={}, metadata={})

    def poison(payload):  # NaN written by a diverged training run: the hash matches
        payload["state_dict"]["convs.1.linear.bias"][3] = math.nan
        payload["weights_sha256"] = weights_sha256(payload["state_dict"])

    _rewrite(path, poison)
    with pytest.raises(CheckpointError, match=r"nan.pt is corrupt: tensor .*convs.1.linear.bias"):
        load_checkpoint(path)


def test_hashless_version_1_files_still_load_with_tensor_and_crc_checks(tmp_path):
    path = save_checkpoint(tmp_path / "v1.pt", _model(), normalization={}, metadata={})

    def downgrade(payload):
        payload["format_version"] = 1
        del payload["weights_sha256"]

    _rewrite(path, downgrade)
    ckpt = load_checkpoint(path)
    assert ckpt.format_version == 1
    _overwrite_tensor_bytes(path, ckpt.model.state_dict()["decoder.0.linear.weight"])
    with pytest.raises(CheckpointError, match="v1.pt is corrupt: zip member .* CRC"):
        load_checkpoint(path)
    _rewrite(path, lambda p: p.update(format_version=2))  # a version 2 file must have hashes
    with pytest.raises(CheckpointError, match="v1.pt is corrupt: its weights_sha256"):
        load_checkpoint(path)


# --- learning -------------------------------------------------------------------------------


def _shape_clouds(rng: np.random.Generator, n_clouds: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Half spheres, half randomly rotated cube surfaces; jittered, normalised."""
    clouds, labels = [], []
    for i in range(n_clouds):
        if i % 2 == 0:
            p = rng.normal(size=(n, 3))
            p /= np.linalg.norm(p, axis=1, keepdims=True)
        else:
            p = rng.uniform(-1, 1, size=(n, 3))
            axis = rng.integers(0, 3, size=n)
            p[np.arange(n), axis] = rng.choice([-1.0, 1.0], size=n)
            q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            p = p @ q.T
        p += rng.uniform(-0.01, 0.01, size=p.shape)
        clouds.append(normalize_cloud(p)[0])
        labels.append(i % 2)
    order = rng.permutation(n_clouds)
    return np.stack(clouds)[order], np.array(labels)[order]


def test_tiny_model_learns_sphere_vs_cube():
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    x_train, y_train = _shape_clouds(rng, 256, 256)
    x_test, y_test = _shape_clouds(rng, 128, 256)
    x_train_t, y_train_t = torch.from_numpy(x_train), torch.from_numpy(y_train)
    model = PointNet(PointNetConfig(base_width=8, n_points=256, n_classes=2))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    model.train()
    first_cd = last_cd = 0.0
    for step in range(100):
        idx = torch.randint(0, len(x_train), (32,), generator=gen)
        xb = x_train_t[idx][:, torch.randperm(256, generator=gen)]  # point shuffle
        out = model(xb)
        ce = torch.nn.functional.cross_entropy(out.logits, y_train_t[idx])
        cd = chamfer_distance(out.reconstruction, xb).mean()
        opt.zero_grad()
        (ce + cd + out.regularizer).backward()
        opt.step()
        first_cd = cd.item() if step == 0 else first_cd
        last_cd = cd.item()
    pred = model.predict(x_test).logits.argmax(1).numpy()
    accuracy = (pred == y_test).mean()
    assert accuracy > 0.9, accuracy
    assert last_cd < 0.7 * first_cd  # the decoder learns too


def test_detector_does_not_import_the_simulator():
    code = (
        "import sys, detector, detector.chamfer, detector.model, detector.checkpoint; "
        "bad = [m for m in ('inspect_env', 'mujoco', 'trimesh') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
