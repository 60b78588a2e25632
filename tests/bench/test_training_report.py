"""bench/training_report.py gathers what the runs and evals wrote, and says what is missing."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_report_collects_stages_models_and_ablations(tmp_path):
    runs = tmp_path / "runs"
    (runs / "default_xl").mkdir(parents=True)
    (runs / "default_xl" / "summary.json").write_text(json.dumps(
        {"loss_first": 2.0, "loss_last": 1.0, "val": [{"step": 10, "glass_iou": 0.5}], "config": {"steps": 10},
         "history_tail": ["dropped"]}))
    ev = runs / "eval" / "xl" / "test"
    ev.mkdir(parents=True)
    ev.joinpath("results.json").write_text(json.dumps(
        {"n_images": 3, "segmentation": {"glass_iou": 0.7, "glass_iou_glass_images": 0.5}, "depth": {"abs_rel": 0.25},
         "glass_depth": {"sensor": {"abs_rel": 1.2}, "no_filter": {"abs_rel": 0.9}, "mask_filter": {"abs_rel": 0.3}},
         "per_image": [{"name": "a"}], "model": {"name": "m", "source": "/somewhere/local"}}))
    abl = runs / "eval" / "abl6k_positional" / "test"
    abl.mkdir(parents=True)
    abl.joinpath("results.json").write_text(json.dumps({"n_images": 3, "segmentation": {"glass_iou": 0.2},
                                                        "depth": {}}))
    out = tmp_path / "results"
    r = subprocess.run([sys.executable, str(REPO / "bench" / "training_report.py"), "--runs", str(runs),
                        "--out", str(out), "--markdown"], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    d = json.loads((out / "training_default.json").read_text())
    stages = {s["run_dir"].rsplit("/", 1)[-1]: s for s in d["stages"]}
    assert stages["default"]["missing"] and stages["default_xl"]["loss_last"] == 1.0
    assert "history_tail" not in stages["default_xl"]
    shipped = d["models"]["shipped: stage 4"]["synthetic_test"]
    assert shipped["segmentation"]["glass_iou"] == 0.7
    assert "per_image" not in shipped and "source" not in shipped["model"]
    a = json.loads((out / "training_ablations.json").read_text())
    assert a["runs"]["positional"]["test"]["segmentation"]["glass_iou"] == 0.2
    assert a["runs"]["clip"]["test"] is None and "--task-switcher positional" in a["runs"]["positional"]["command"]
    # the markdown row of the shipped model: IoU 70.0 / 50.0, AbsRel 0.250, filter gain 0.9 / 0.3
    row = "| shipped: stage 4, synthetic test | 70.0 | 50.0 | - | - | 0.250 | - | 1.200 | 0.900 | 0.300 | 3.00x | - |"
    assert row in r.stdout
    assert "(not evaluated)" in r.stdout
