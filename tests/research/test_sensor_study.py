import json

import pytest

from research.sensor_study import collect


def test_a_level_run_here_joins_the_levels_collected_before(tmp_path):
    cells = tmp_path / "device_noise0" / "cells"
    cells.mkdir(parents=True)
    for f in range(5):
        for method, mse in (("ours", 4.0 + f), ("ours_window", 2.0 + f), ("noise_floor", 1.0)):
            (cells / f"{method}_f{f}_s0.json").write_text(json.dumps({"mse": mse}))
    before = [{"sensors": "exact", "noise_counts": None, "ratio": 0.2}, {"sensors": "device", "noise_counts": 1}]
    kept = {"sweep": before, "device": {"rows": {}}, "measurement_error": {"position_error_sd": 1e-4}}
    doc = collect(tmp_path, kept=kept)
    assert [(r["sensors"], r["noise_counts"]) for r in doc["sweep"]] == [("exact", None), ("device", 0), ("device", 1)]
    new = doc["sweep"][1]
    assert new["folds"] == 5 and new["ours"] == pytest.approx(6.0) and new["ours_window"] == pytest.approx(4.0)
    assert new["ratio"] == pytest.approx(sum((2 + f) / (4 + f) for f in range(5)) / 5)
    assert new["excess_ratio"] == pytest.approx(sum((1 + f) / (3 + f) for f in range(5)) / 5)
    assert doc["device"] is kept["device"] and doc["sweep"][0] is before[0]
