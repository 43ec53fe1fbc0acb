"""The thesis reproduction runs end to end at toy sizes and reports every experiment."""

import json

import pytest

from inspect_env.thesis import ThesisConfig, reproduce

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_reproduction_writes_every_table(tmp_path):
    config = ThesisConfig(
        train_per_object=4,
        test_per_object=4,
        damaged_per_object=3,
        classifier_points=64,
        autoencoder_points=64,
        classifier_epochs=1,
        autoencoder_epochs=1,
    )
    results = reproduce(tmp_path, config)
    assert set(results["ch4"]) == {"full", "targeted", "random", "mixed"}
    assert all(0.0 <= v <= 1.0 for v in results["ch4"].values())
    for chapter in ("ch5.1", "ch5.2", "ch6"):
        assert 0.0 <= results[chapter]["auroc"] <= 1.0
        assert results[chapter]["n_damaged"] == 12 and results[chapter]["n_normal"] == 16
    assert results["ch6"]["parameters"] < results["ch5.2"]["parameters"]  # tuned is smaller
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["ch4"] == results["ch4"]
    text = (tmp_path / "README.md").read_text()
    assert "| mixed |" in text and "97.8%" in text and "Ch. 6 tuned" in text
    assert (tmp_path / "results.png").stat().st_size > 0 and "results.png" in text
    again = reproduce(tmp_path, config, chapter4=False)  # Ch. 5-6 only, Ch. 4 kept
    assert again["ch4"] == results["ch4"]
