"""Fixed/broken pixel accounting of GSFL against ground truth."""

import numpy as np
import pytest

from sadgs.errors import SadgsError

from sadgs.semantic.truth import TruthReport, count_truth, read_track_instances


def test_fixed_and_broken_counts():
    instance_of_label = np.array([10, 20, 30])  # anchor index → GT instance
    tracker = np.array([0, 0, 1, 1, 2, 0])
    refined = np.array([1, 0, 1, 0, 2, 2])
    truth = np.array([20, 10, 20, 20, 0, 30])
    c = count_truth(tracker, refined, truth, instance_of_label)
    # right: p1, p2, p3 ; wrong: p0, p4 (GT background), p5
    assert (c.right, c.wrong, c.wrong_on_background) == (3, 3, 1)
    assert c.fixed == 2  # p0 → 20, p5 → 30
    assert c.broken == 1  # p3 20 → 10
    report = TruthReport({"a": c, "b": c})
    total = report.as_dict()["total"]
    assert total["fixed"] == 4 and total["fixed_fraction"] == 4 / 6 and total["broken_fraction"] == 2 / 6
    assert report.csv().splitlines()[-1] == "total,6,6,2,4,0,2,0,0,0"


def test_track_instances_from_a_mapping(tmp_path):
    (tmp_path / "tracks.json").write_text('{"tracks": {"3": {"name": "mug", "object_id": 7}, "4": {"object_id": 8}}}')
    assert read_track_instances(tmp_path / "tracks.json") == {3: 7, 4: 8}
    (tmp_path / "tracks.json").write_text('{"tracks": {"3": {"name": "mug"}}}')
    with pytest.raises(SadgsError, match="track '3' has no integer object_id"):
        read_track_instances(tmp_path / "tracks.json")


def test_which_gate_stopped_the_wrong_pixels():
    import torch

    from sadgs.semantic.gates import refine_labels

    # 4 wrong pixels (tracker says anchor 0 = instance 10, truth is instance 20 = anchor 1)
    sim = torch.tensor([[0.9, 0.1], [0.0, 0.5], [0.0, 0.62], [0.0, 0.9]])
    sim[2, 0] = 0.6  # margin 0.02 < 0.05
    consistency = torch.tensor([0.95, 0.5, 0.5, 0.5])
    tracker = torch.zeros(4, dtype=torch.long)
    r = refine_labels(sim, tracker, consistency, tau_conf=0.6, tau_acc=0.6, margin=0.05)
    c = count_truth(tracker.numpy(), r.labels.numpy(), np.full(4, 20), np.array([10, 20]), r)
    assert (c.wrong, c.fixed) == (4, 1)
    assert (c.wrong_not_candidate, c.wrong_low_similarity, c.wrong_small_margin) == (1, 1, 1)
