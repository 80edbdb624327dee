"""experiments/select_oracle.py: the per-pixel oracle over the select head's candidates."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from tests.test_main import tiny_dataset_root

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import select_oracle  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


def test_oracle_picks_the_candidate_closest_to_the_gt_and_keeps_the_fill_without_gt():
    candidates = torch.tensor([[10.0, 20.0], [4.0, 18.0], [12.0, 30.0]]).reshape(1, 3, 1, 2)  # N x K x H x W
    gt = torch.tensor([[11.5, 0.0]]).reshape(1, 1, 1, 2)
    picked = select_oracle.oracle_pick(candidates, gt)
    assert picked.shape == (1, 1, 1, 2)
    assert picked.flatten().tolist() == [12.0, 20.0]


def test_a_larger_candidate_set_never_scores_worse(tmp_path_factory, capsys):
    root = tiny_dataset_root(tmp_path_factory)
    out = tmp_path_factory.mktemp("oracle")
    assert select_oracle.main(["--data-folder", str(root), "--splits", "full", "--threads", "1",
                               "--out", str(out)]) == 0
    assert "oracle_select" in capsys.readouterr().out
    scores = json.loads((out / "select_oracle.json").read_text())["full"]
    for key in ("rmse", "mae"):
        assert scores["oracle_select"][key] <= scores["oracle_5px"][key] <= scores["ip_basic"][key]
    assert scores["oracle_select"]["rmse"] < scores["ip_basic"]["rmse"]  # the synthetic edges leave room
    assert (out / "select_oracle.md").read_text().startswith("| split |")


def test_a_missing_folder_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        select_oracle.main(["--data-folder", str(tmp_path / "absent")])
    assert exc.value.code == 2 and "absent" in capsys.readouterr().err
