"""The one-command evaluation on a tiny configuration: every stage runs, tables and plots appear, a
second run reuses the finished stages."""

import dataclasses
import json
import shutil

import pytest

from experiments import paper, proxy_ablation
from fgcltp_jax.eval.proxy_ablation import EFFECTS
from tests.test_pretrain import TINY_TEXT
from fgcltp_jax.models.fgcltp import ModelConfig


def test_paper_pipeline_tiny(tmp_path, capsys, monkeypatch):
    base = paper.PRESETS["cpu-small"]
    pretrain = dataclasses.replace(
        base.pretrain,
        model=ModelConfig(point_preset="tiny", image_preset="tiny", embed_dim=32, text=TINY_TEXT),
        pretrained_text=False,
        paraphrases=False,
        batch_size=16,
        max_steps=6,
        progress=False,
    )
    config = dataclasses.replace(base, out=tmp_path / "paper", source_samples=96, target_samples=192, touches_per_shard=8,
                                 variants=("fgcltp", "image2d"), pretrain=pretrain, eval_batch=32)
    paper.run(config)
    # The real-proxy ablation on the same run: a row per effect, the clean row equal to Table III's source row.
    ablation = proxy_ablation.run(proxy_ablation.AblationConfig(), config)
    assert set(ablation["rows"]) == {"clean", "all effects", *[f"without {e}" for e in EFFECTS]}
    transfer = json.loads((tmp_path / "paper" / "eval" / "transfer.json").read_text())
    assert ablation["rows"]["clean"]["average"]["accuracy"] == pytest.approx(transfer["gelstereo2"]["transfer"]["average"]["accuracy"], abs=1e-6)
    assert (tmp_path / "paper" / "proxy_ablation" / "proxy_ablation.md").exists()
    report = tmp_path / "paper" / "report"
    for name in ("fig5_classification.md", "fig5_classification.csv", "table2_regression.md", "table3_transfer.md",
                 "zero_shot.md", "fig5_classification.png", "table3_transfer.png", "results.json"):
        assert (report / name).exists(), name
    results = json.loads((report / "results.json").read_text())
    assert set(results["variants"]) == {"fgcltp", "image2d"}
    assert 0.0 <= results["variants"]["fgcltp"]["probes"]["depth"]["accuracy"] <= 1.0
    out = capsys.readouterr().out
    assert "Table III" in out and "decoded:" in out
    # A rerun reuses every stage: a finished variant is not even rebuilt to take no step.
    monkeypatch.setattr(paper, "train", lambda *a, **k: pytest.fail("a finished variant was trained again"))
    paper.run(config)
    assert "reusing" in capsys.readouterr().out
    # The evaluations alone carry a run: without its checkpoints nothing trains, the report is whole.
    shutil.rmtree(tmp_path / "paper" / "runs")
    (report / "results.json").unlink()
    paper.run(config)
    out = capsys.readouterr().out
    assert "no touch to describe" in out and "Table III" in out
    assert set(json.loads((report / "results.json").read_text())["variants"]) == {"fgcltp", "image2d"}

    # The report alone, from the eval JSONs brought back from elsewhere: no data, no training, and a
    # variant not evaluated yet is named rather than silently missing.
    shutil.rmtree(tmp_path / "paper" / "data")
    (tmp_path / "paper" / "eval" / "image2d.json").unlink()
    (report / "results.json").unlink()
    paper.run(dataclasses.replace(config, report_only=True, variants=("fgcltp", "cltp", "image2d")))
    out = capsys.readouterr().out
    assert "Table III" in out and "left out of the report: cltp, image2d" in out
    saved = json.loads((report / "results.json").read_text())
    assert set(saved["variants"]) == {"fgcltp"} and saved["not_evaluated"] == ["cltp", "image2d"]
    assert not (tmp_path / "paper" / "data").exists()
    with pytest.raises(FileNotFoundError, match="no evaluation results"):
        paper.run(dataclasses.replace(config, report_only=True, variants=("cltp",)))
    (tmp_path / "paper" / "eval" / "fgcltp.json").write_text('{"probes": ')  # a torn copy
    with pytest.raises(ValueError, match="fgcltp.json is not a readable stage result.*delete it"):
        paper.run(dataclasses.replace(config, report_only=True))
