"""Dataset mixing (detector.mixing): order, clean subsampling, sources, bad input."""

import numpy as np
import pytest

from detector.dataset import CloudRecord, write_dataset
from detector.mixing import main, mix_datasets


def _part(root, n, damaged_every):
    rng = np.random.default_rng(n)
    records = []
    for i in range(n):
        damaged = i % damaged_every == 0
        mask = np.zeros(20, bool)
        mask[:3] = damaged
        records.append(
            CloudRecord(rng.normal(size=(20, 3)), mask, 0, damaged, np.eye(4), tier=int(damaged))
        )
    return write_dataset(root, records, generator={"name": "toy"}, seed=0, sources=["x"])


def test_mix_keeps_damage_thins_clean_and_orders_parts(tmp_path):
    a = _part(tmp_path / "a", 10, 2)
    b = _part(tmp_path / "b", 40, 4)
    mixed = mix_datasets(tmp_path / "m", [(tmp_path / "a", 1.0), (tmp_path / "b", 0.0)])
    assert len(mixed) == 10 + 10  # all of a, only b's 10 damaged
    assert list(mixed.sources) == [0] * 10 + [1] * 10
    np.testing.assert_array_equal(mixed[0].points, a[0].points)
    np.testing.assert_array_equal(mixed[10].points, b[0].points)
    assert mixed.meta["generator"]["parts"][1]["keep_clean"] == 0.0
    again = mix_datasets(tmp_path / "m", [(tmp_path / "a", 1.0), (tmp_path / "b", 0.0)])
    assert len(again) == len(mixed)  # resumed, complete: nothing added


def test_bad_keep_clean_names_the_part(tmp_path, capsys):
    _part(tmp_path / "a", 4, 2)
    with pytest.raises(ValueError, match="keep_clean"):
        mix_datasets(tmp_path / "m", [(tmp_path / "a", 1.5)])
    assert main(["--out", str(tmp_path / "m"), f"{tmp_path / 'a'}:2"]) == 2
    assert "keep_clean" in capsys.readouterr().err
