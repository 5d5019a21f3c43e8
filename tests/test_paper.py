"""The paper's study on a tiny configuration, run once for the module: every stage runs, the tables and
plots appear and agree with the results, a second run reuses the finished stages, the evaluations
alone carry a run, and the report can be written from them alone. Tests that change the output work
on a copy of it."""

import contextlib
import csv
import dataclasses
import io
import json
import shutil
import types

import numpy as np
import pytest

from experiments import proxy_ablation
from fgcltp_jax import eval as registry
from fgcltp_jax.eval import study
from fgcltp_jax.eval.evaluators import PROBE_TASKS
from fgcltp_jax.eval.proxy_ablation import EFFECTS
from fgcltp_jax.eval.regression import QUANTITIES
from fgcltp_jax.models.fgcltp import ModelConfig
from tests.conftest import TINY_TEXT, use_session_cache

REPORT_FILES = ("fig5_classification.md", "fig5_classification.csv", "table2_regression.md", "table3_transfer.md",
                "zero_shot.md", "fig5_classification.png", "table3_transfer.png", "results.json")


def tiny_paper(out) -> study.PaperConfig:
    base = study.PAPER_PRESETS["cpu-small"]
    pretrain = dataclasses.replace(
        base.pretrain,
        model=ModelConfig(point_preset="tiny", image_preset="tiny", embed_dim=32, text=TINY_TEXT),
        pretrained_text=False,
        paraphrases=False,
        batch_size=16,
        max_steps=6,
        progress=False,
    )
    # compilation_cache off: the study compiles through the tests' session cache (conftest), not its own folder
    return dataclasses.replace(base, out=out, source_samples=96, target_samples=192, touches_per_shard=8,
                               variants=("fgcltp", "image2d"), pretrain=pretrain, eval_batch=32, compilation_cache=False, compile_ahead=True)


@pytest.fixture(scope="module")
def paper(tmp_path_factory, _session_compilation_cache):
    """The whole study, then the real-proxy ablation on the same run; what they printed and saved."""
    use_session_cache(_session_compilation_cache)  # before the autouse fixture: the study compiles ahead into it
    config = tiny_paper(tmp_path_factory.mktemp("paper") / "paper")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        returned = study.run(config)
        ablation = proxy_ablation.run(proxy_ablation.AblationConfig(), config)
    results = json.loads((config.out / "report" / "results.json").read_text())
    return types.SimpleNamespace(config=config, returned=returned, results=results, ablation=ablation, printed=printed.getvalue())


def copy_of(paper, tmp_path, *keep) -> study.PaperConfig:
    """The study's config on a copy of the folders ``keep`` of its output."""
    for name in keep:
        shutil.copytree(paper.config.out / name, tmp_path / "paper" / name)
    return dataclasses.replace(paper.config, out=tmp_path / "paper")


def csv_table(path) -> list[list[str]]:
    with open(path) as f:
        return list(csv.reader(f))


def csv_rows(path) -> dict[str, list[str]]:
    """The table's rows by their first cell."""
    return {row[0]: row[1:] for row in csv_table(path)[1:]}


def test_every_stage_writes_its_tables_plots_and_results(paper):
    report = paper.config.out / "report"
    for name in REPORT_FILES:
        assert (report / name).exists(), name
    assert set(paper.results["variants"]) == {"fgcltp", "image2d"}
    evaluators = {"probes", "regression", "zero_shot", "zero_shot_regression", "transfer"}
    assert set(paper.results["variants"]["fgcltp"]) == evaluators | {"timing", "seconds"}
    timing = paper.results["variants"]["fgcltp"]["timing"]  # the stage part by part: its inputs, then each evaluator
    assert set(timing) == evaluators | {"inputs"} and all(t >= 0 for t in timing.values())
    assert json.dumps(paper.returned, sort_keys=True) == json.dumps(paper.results, sort_keys=True)
    assert "Table III" in paper.printed and "decoded:" in paper.printed
    assert "compiled ahead in" in paper.printed  # image2d's programs, while fgcltp trained


def test_the_probes_difference_has_a_bootstrap_interval_over_test_touches(paper):
    """One seed a variant still gets the test-set interval of its difference from fgcltp, in a table,
    a plot and results.json; the difference on the whole test split is the tables' own."""
    report = paper.config.out / "report"
    assert (report / "fig5_classification_bootstrap_vs_fgcltp.md").is_file() and (report / "fig5_classification_bootstrap_vs_fgcltp.png").is_file()
    got = paper.results["intervals"]["fig5_classification_bootstrap_vs_fgcltp"]["image2d"]
    assert (report / "zero_shot_fair_bootstrap_vs_fgcltp.md").is_file()  # the zero-shot's too, plain and fair
    probes = {v: paper.results["variants"][v]["probes"] for v in ("fgcltp", "image2d")}
    for task in ("depth", "average"):
        acc = lambda v: probes[v][task]["accuracy"]  # noqa: E731
        assert got[task]["mean"] == pytest.approx(acc("image2d") - acc("fgcltp"))
        assert got[task]["low"] <= got[task]["mean"] <= got[task]["high"]
    touches = probes["fgcltp"]["depth"]["by_touch"]
    assert sum(touches["count"]) == probes["fgcltp"]["depth"]["num_test"] and len(touches["touch"]) < sum(touches["count"])


def test_the_tables_show_the_results(paper):
    report = paper.config.out / "report"
    fig5 = csv_rows(report / "fig5_classification.csv")
    table2 = csv_rows(report / "table2_regression.csv")
    for variant, result in paper.results["variants"].items():
        probes = result["probes"]
        quantities = [probes[t]["accuracy"] for t in ("depth", "area", "position", "slide", "twist") if probes[t].get("accuracy") is not None]
        expected = [probes[t].get("accuracy") for t in PROBE_TASKS] + [probes["average"]["accuracy"], float(np.mean(quantities))]
        assert fig5[variant] == ["" if v is None else str(round(v, 6)) for v in expected]
        assert float(table2[variant][-3]) == pytest.approx(result["regression"]["macro"]["mae"], abs=1e-6)
    header = csv_table(report / "table2_regression.csv")[0]
    assert header[:4] == ["method", "depth MAE", "depth RMSE", "depth R2"] and header[-3:] == ["avg MAE", "avg RMSE", "avg R2"]
    transfer = csv_table(report / "table3_transfer.csv")
    assert [row[:3] for row in transfer[1:]] == [[variant, *labels] for variant in ("fgcltp", "image2d") for labels in (
        ["gelstereo2 (source)", "source probes"],
        ["gelstereo2 real-proxy", "source probes"], ["gelstereo2 real-proxy", "target probes"],
        ["dmtac (unseen sensor)", "source probes"], ["dmtac (unseen sensor)", "target probes"],
    )]
    gaps = csv_rows(report / "table3_gaps.csv")
    assert float(gaps["image2d"][0]) == pytest.approx(paper.results["variants"]["image2d"]["transfer"]["sim_to_real_gap"], abs=1e-6)


def test_probe_results_count_what_they_score(paper):
    for result in paper.results["variants"].values():
        probes = result["probes"]
        assert probes["average"]["tasks"]
        for task in probes["average"]["tasks"]:
            p = probes[task]
            confusion = np.asarray(p["confusion"])
            assert confusion.sum() == p["num_test"] > 0
            assert p["accuracy"] == pytest.approx(np.trace(confusion) / p["num_test"])
            assert p["majority"] == pytest.approx(confusion.sum(axis=1).max() / p["num_test"])
        assert probes["average"]["accuracy"] == pytest.approx(np.mean([probes[t]["accuracy"] for t in probes["average"]["tasks"]]))


def test_transfer_source_row_is_the_probe_evaluation_and_depth_is_learnt(paper):
    # The source-fitted probes of Table III are fitted on the same features as Fig. 5's: equal.
    transfer, probes = paper.results["variants"]["fgcltp"]["transfer"], paper.results["variants"]["fgcltp"]["probes"]
    for task in PROBE_TASKS:
        assert transfer["gelstereo2"]["transfer"][task].get("accuracy") == probes[task].get("accuracy"), task
    source = transfer["gelstereo2"]["transfer"]["average"]["accuracy"]
    assert transfer["sim_to_real_gap"] == pytest.approx(source - transfer["gelstereo2_proxy"]["transfer"]["average"]["accuracy"])
    assert transfer["cross_sensor_gap"] == pytest.approx(source - transfer["dmtac"]["transfer"]["average"]["accuracy"])
    # dmtac's test split spreads over the depth bins (the source's tiny one has a single bin): its
    # depth is readable from the 6-step encoder, so a probe fitted there beats the majority rate.
    depth = transfer["dmtac"]["target_fitted"]["depth"]
    assert depth["accuracy"] > depth["majority"]


def test_regression_metrics_are_consistent(paper):
    for result in paper.results["variants"].values():
        reg = result["regression"]
        for q in QUANTITIES:
            if reg[q]["n"]:
                assert 0 <= reg[q]["mae"] <= reg[q]["rmse"], q
                assert len(reg[q]["prediction"]) == reg[q]["n"], q
        assert reg["macro"]["mae"] == pytest.approx(np.nanmean([reg[q]["mae"] for q in QUANTITIES]))
    assert paper.results["variants"]["fgcltp"]["regression"]["depth"]["n"] == paper.results["variants"]["fgcltp"]["probes"]["depth"]["num_test"]


def test_zero_shot_scores_every_valid_test_label(paper):
    for result in paper.results["variants"].values():
        zs, probes = result["zero_shot"], result["probes"]
        for task in PROBE_TASKS:
            assert np.asarray(zs[task]["confusion"]).sum() == zs[task]["count"], task
            assert zs[task]["accuracy"] == pytest.approx(np.trace(np.asarray(zs[task]["confusion"])) / zs[task]["count"]), task
        assert zs["depth"]["count"] == probes["depth"]["num_test"]


def test_zero_shot_regression_reads_every_slot_in_the_variants_style(paper):
    for variant, style in (("fgcltp", "tokens"), ("image2d", "words")):
        result = paper.results["variants"][variant]["zero_shot_regression"]
        assert result["style"] == style and 0 < result["temperature"] <= 100
        depth = result["depth"]
        assert 0 < depth["count"] <= paper.results["variants"][variant]["probes"]["depth"]["num_test"]  # touches in contact
        assert depth["candidates"] == (41 if style == "tokens" else 4) and depth["expected_error"] >= 0
    table = csv_rows(paper.config.out / "report" / "zero_shot_regression.csv")
    assert float(table["fgcltp"][0]) == pytest.approx(paper.results["variants"]["fgcltp"]["zero_shot_regression"]["depth"]["expected_error"], abs=1e-6)


def test_proxy_ablation_has_a_row_per_effect_and_the_clean_row_of_table_iii(paper):
    rows = paper.ablation["rows"]
    assert set(rows) == {"clean", "all effects", *[f"without {e}" for e in EFFECTS]}
    transfer = json.loads((paper.config.out / "eval" / "fgcltp.json").read_text())["transfer"]
    assert rows["clean"]["average"]["accuracy"] == pytest.approx(transfer["gelstereo2"]["transfer"]["average"]["accuracy"], abs=1e-6)
    assert (paper.config.out / "proxy_ablation" / "proxy_ablation.md").exists()


def test_a_rerun_reuses_every_stage(paper, capsys, monkeypatch):
    # Not even a finished variant is rebuilt to take no step; the report comes out the same.
    monkeypatch.setattr(study, "train", lambda *a, **k: pytest.fail("a finished variant was trained again"))
    again = study.run(paper.config)
    assert "reusing" in capsys.readouterr().out
    assert json.dumps(again, sort_keys=True) == json.dumps(paper.results, sort_keys=True)


def test_the_evaluations_alone_carry_a_run(paper, tmp_path, capsys, monkeypatch):
    # Without its checkpoints nothing trains and the report is whole.
    monkeypatch.setattr(study, "train", lambda *a, **k: pytest.fail("a variant with its evaluations was trained again"))
    config = copy_of(paper, tmp_path, "data", "eval")
    study.run(config)
    out = capsys.readouterr().out
    assert "no touch to describe" in out and "Table III" in out
    assert set(json.loads((config.out / "report" / "results.json").read_text())["variants"]) == {"fgcltp", "image2d"}


def test_report_only_from_the_eval_folder_names_what_is_missing(paper, tmp_path, capsys):
    # The eval JSONs brought back from elsewhere: no data, no training, the same tables, and a variant
    # not evaluated yet is named rather than silently missing.
    config = copy_of(paper, tmp_path, "eval")
    (config.out / "eval" / "image2d.json").unlink()
    study.run(dataclasses.replace(config, report_only=True, variants=("fgcltp", "cltp", "image2d")))
    out = capsys.readouterr().out
    assert "Table III" in out and "left out of the report: cltp, image2d" in out
    report = config.out / "report"
    saved = json.loads((report / "results.json").read_text())
    assert set(saved["variants"]) == {"fgcltp"} and saved["not_evaluated"] == ["cltp", "image2d"]
    assert not (config.out / "data").exists()
    original = paper.config.out / "report"
    fgcltp_rows = lambda folder: [row for row in csv_table(folder / "table3_transfer.csv") if row[0] in ("method", "fgcltp")]  # noqa: E731
    assert fgcltp_rows(report) == fgcltp_rows(original)
    assert csv_rows(report / "fig5_classification.csv")["fgcltp"] == csv_rows(original / "fig5_classification.csv")["fgcltp"]


def test_report_only_without_results_or_with_a_torn_file_fails(paper, tmp_path):
    config = copy_of(paper, tmp_path, "eval")
    with pytest.raises(FileNotFoundError, match="no evaluation results"):
        study.run(dataclasses.replace(config, report_only=True, variants=("cltp",)))
    (config.out / "eval" / "fgcltp.json").write_text('{"probes": ')  # a torn copy
    with pytest.raises(ValueError, match="fgcltp.json is not a readable stage result.*delete it"):
        study.run(dataclasses.replace(config, report_only=True))


def test_evals_pick_the_evaluators_of_the_report(paper, tmp_path, capsys):
    config = dataclasses.replace(copy_of(paper, tmp_path, "eval"), report_only=True, evals=("probes", "transfer"))
    study.run(config)
    out = capsys.readouterr().out
    assert "Fig. 5" in out and "Table III" in out and "Table II)" not in out and "Zero-shot" not in out
    assert not (config.out / "report" / "table2_regression.md").exists()
    with pytest.raises(KeyError, match="unknown evaluator 'nope'.*probes, regression, zero_shot, transfer"):
        study.run(dataclasses.replace(config, evals=("probes", "nope")))


def test_a_newly_selected_evaluator_is_added_to_a_finished_stage(paper, tmp_path, capsys, monkeypatch):
    # fgcltp's stage lost its regression: a run computes that alone, and gets the same numbers.
    monkeypatch.setattr(study, "train", lambda *a, **k: pytest.fail("trained again"))
    config = dataclasses.replace(copy_of(paper, tmp_path, "data", "eval", "runs"), variants=("fgcltp",), evals=("probes", "regression"))
    stage = config.out / "eval" / "fgcltp.json"
    stored = json.loads(stage.read_text())
    timing = {k: v for k, v in stored["timing"].items() if k != "regression"}
    stage.write_text(json.dumps({**{k: v for k, v in stored.items() if k != "regression"}, "timing": timing}))
    results = study.run(config)
    assert "adding regression to" in capsys.readouterr().out
    assert set(results["variants"]["fgcltp"]["timing"]) == set(timing) | {"regression"}  # the earlier parts kept
    assert json.dumps(results["variants"]["fgcltp"]["regression"]) == json.dumps(stored["regression"])
    assert json.dumps(results["variants"]["fgcltp"]["probes"]) == json.dumps(stored["probes"])


def test_the_registry():
    assert registry.names()[:4] == ("probes", "regression", "zero_shot", "transfer")
    assert [name for name in registry.names() if registry.get(name).needs.model] == ["zero_shot", "zero_shot_regression", "describe"]
    assert registry.get("transfer").variant is None and registry.get("probes").variant is None
    assert [name for name in registry.names() if registry.get(name).needs.text] == ["zero_shot", "zero_shot_regression", "describe"]
    assert set(registry.get("transfer").needs.features) >= {("gelstereo2", "train"), ("dmtac", "test")}

    class Another(registry.Evaluator):
        name = "probes"

    with pytest.raises(ValueError, match="taken"):
        registry.register(Another)


@pytest.mark.slow  # a second study's training; vmapped seeds: test_pretrain_seeds, the study's seed rows: test_rows_and_runs_of_the_extension_and_of_seeds
def test_seeds_train_as_one_program_and_report_a_row_each(paper, tmp_path, capsys):
    config = dataclasses.replace(copy_of(paper, tmp_path, "data"), seeds=2, variants=("fgcltp",), evals=("probes",))
    results = study.run(config)
    assert sorted(results["variants"]) == ["fgcltp s0", "fgcltp s1"]
    for seed in (0, 1):
        assert (config.out / "eval" / f"fgcltp.s{seed}.json").is_file()
        assert (config.out / "runs" / "fgcltp" / f"seed{seed}" / "checkpoints").is_dir()
    a, b = (results["variants"][f"fgcltp s{s}"]["probes"] for s in (0, 1))
    assert a != b  # two encoders, not one evaluated twice
    table = csv_table(config.out / "report" / "fig5_classification.csv")
    assert "fgcltp s0" in str(table) and "fgcltp s1" in str(table)
    assert (config.out / "report" / "fig5_classification_seeds.png").is_file()  # the mean and its sd over seeds, plotted
    capsys.readouterr()
    study.run(config)  # a rerun trains and evaluates nothing again
    out = capsys.readouterr().out
    assert "not needed: fgcltp's evaluation stages are done" in out and "reusing" in out and "[evaluate] fgcltp s1" in out


def test_a_study_of_another_config_is_refused_on_the_same_out(paper, tmp_path):
    config = copy_of(paper, tmp_path, "eval")
    with pytest.raises(ValueError, match="another config.*data_seed"):
        study.run(dataclasses.replace(config, data_seed=1, report_only=True))
    with pytest.raises(ValueError, match="another config.*pretrain.model"):
        study.run(dataclasses.replace(config, displacement_channels=True))
    (config.out / "eval" / "study.json").unlink()  # an older version's folder: evaluations without a record
    with pytest.raises(ValueError, match="without a record"):
        study.run(config)


def test_rows_and_runs_of_the_extension_and_of_seeds():
    config = dataclasses.replace(study.PAPER_PRESETS["cpu-small"], displacement_channels=True, seeds=2, seed=3)
    assert study.rows(config, "fgcltp") == ["fgcltp disp s3", "fgcltp disp s4"]
    run = study.run_config(config, "cltp", study.Path("data"))
    assert run.workdir.endswith("runs/cltp_disp") and run.model.displacement_channels and run.seeds == 2
    plain = study.run_config(study.PAPER_PRESETS["cpu-small"], "cltp", study.Path("data"))
    assert plain.workdir.endswith("runs/cltp") and not plain.model.displacement_channels
    assert study.dataset_specs(dataclasses.replace(config, data_seed=5))["gelstereo2"].seed == 5  # apart from the pretraining seed
    assert all(spec.split_by_object for spec in study.dataset_specs(dataclasses.replace(config, split_by_object=True)).values())
    assert not any(spec.split_by_object for spec in study.dataset_specs(config).values())
    assert [name for name, _ in study.stages(config, "touch_image")] == ["touch_image disp s3", "touch_image disp s4"]
    assert [e.name for e in study.stages(config, "touch_image")[0][1]] == ["probes", "regression", "transfer"]  # no text: no zero-shot


@pytest.mark.slow  # the evaluators' own tests cover them in the default run
def test_the_extra_evaluators_run_on_a_finished_study(paper, tmp_path, monkeypatch):
    # fine probes and the slot-by-slot description scores, added to the finished stages (label
    # efficiency: its own test)
    monkeypatch.setattr(study, "train", lambda *a, **k: pytest.fail("trained again"))
    config = dataclasses.replace(copy_of(paper, tmp_path, "data", "eval", "runs"), evals=("fine_probes", "describe"))
    results = study.run(config)
    fgcltp, image2d = results["variants"]["fgcltp"], results["variants"]["image2d"]
    assert fgcltp["fine_probes"]["depth"].get("classes", 16) == 16
    assert fgcltp["describe"]["style"] == "tokens" and image2d["describe"]["style"] == "words"
    for stem in ("fine_probes", "describe"):
        assert (config.out / "report" / f"{stem}.md").exists(), stem


def test_a_variants_seed_rows_are_evaluated_together_and_resume_at_the_first_missing_evaluator(tmp_path, monkeypatch):
    """Each evaluator runs once over all of a variant's seed rows (``run_many``) and is written into every
    row's stage before the next starts: an evaluation stopped in its second evaluator keeps the first's
    results, and the rerun runs only the second."""
    config = dataclasses.replace(study.PAPER_PRESETS["cpu-small"], out=tmp_path, seeds=2)
    calls = []

    class Counting(registry.Evaluator):
        needs = registry.Needs(features=(("gelstereo2", "test"),))
        fail = False

        def run(self, inputs):
            return self.run_many([inputs])[0]

        def run_many(self, inputs):
            calls.append((self.name, [one.features["gelstereo2", "test"]["row"] for one in inputs]))
            if self.fail:
                raise KeyboardInterrupt  # the run stopped here
            return [{"row": one.features["gelstereo2", "test"]["row"], "by": self.name} for one in inputs]

    first, second = Counting(), Counting()
    first.name, second.name, second.fail = "first", "second", True

    class Cache:
        def __init__(self, row):
            self.row = row

        def inputs(self, needs, seed=0):
            return registry.Inputs(features={key: {"row": self.row} for key in needs.features}, seed=seed)

    rows = study.rows(config, "fgcltp")
    monkeypatch.setattr(study, "stages", lambda config, variant: [(row, (first, second)) for row in rows])
    features = {row: Cache(row) for row in rows}
    with pytest.raises(KeyboardInterrupt):
        study.evaluate(config, "fgcltp", features, {"variants": {}})
    for row in rows:
        stored = json.loads((tmp_path / "eval" / f"{row.replace(' ', '.')}.json").read_text())
        assert stored["first"] == {"row": row, "by": "first"} and "second" not in stored and set(stored["timing"]) == {"inputs", "first"}
    second.fail = False
    results = {"variants": {}}
    study.evaluate(config, "fgcltp", features, results)
    assert calls == [("first", rows), ("second", rows), ("second", rows)]  # the first not run again
    for row in rows:
        assert results["variants"][row]["second"] == {"row": row, "by": "second"} and results["variants"][row]["first"]["row"] == row
        assert set(results["variants"][row]["timing"]) == {"inputs", "first", "second"}
    study.evaluate(config, "fgcltp", features, {"variants": {}})
    assert len(calls) == 3  # all done: nothing runs
